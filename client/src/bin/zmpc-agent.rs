//! The zmpc edge agent. All logic lives in the `zmpc_client` library.

fn main() -> anyhow::Result<()> {
    zmpc_client::cli::main()
}
