//! `zmpc-faults`: see `zmpc_tools::faults::cli`.

fn main() -> anyhow::Result<()> {
    zmpc_tools::faults::cli::main()
}
