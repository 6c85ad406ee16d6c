//! `zmpc-load`: see `zmpc_tools::load::cli`.

fn main() -> anyhow::Result<()> {
    zmpc_tools::load::cli::main()
}
