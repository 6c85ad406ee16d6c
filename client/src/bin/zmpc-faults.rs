//! `zmpc-faults`: see `zmpc_client::faults::cli`.

fn main() -> anyhow::Result<()> {
    zmpc_client::faults::cli::main()
}
