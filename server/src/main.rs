//! `zmpc-server`: parses flags, sets up tracing and runs the library.

use clap::Parser;
use zmpc_server::{ServerArgs, ServerConfig};

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    zmpc_server::init_tracing();
    let args = ServerArgs::parse();
    let config = ServerConfig::from_args(&args, std::env::var("ZMPC_ADMIN_TOKEN").ok())?;
    #[cfg(feature = "demo")]
    if args.demo {
        return zmpc_server::run_demo(&config, &args.demo_out).await;
    }
    zmpc_server::run(&config, zmpc_server::shutdown_signal()).await?;
    Ok(())
}
