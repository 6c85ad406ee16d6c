//! The zmpc edge agent. All logic lives in the `zmpc_agent` library.

fn main() -> anyhow::Result<()> {
    zmpc_agent::cli::main()
}
