//! `skelgs studio`: the motion editor in the browser (docs/studio.md).

use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Result;
use clap::Args;

#[derive(Args, Debug)]
pub struct StudioArgs {
    /// The asset to view and edit (never changed unless --out names it and a save is
    /// confirmed).
    pub asset: PathBuf,
    /// The dataset the asset was fitted to: its reference video is shown beside the render.
    #[arg(long, value_name = "DIR")]
    pub dataset: Option<PathBuf>,
    /// Port to listen on (0: any free port).
    #[arg(long, default_value_t = 7860)]
    pub port: u16,
    /// Address to listen on. Off loopback the page needs the random token printed at
    /// start; over SSH prefer `ssh -L 7860:localhost:7860 HOST` and the default.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// Where Save writes the edited asset (default: ASSET-edited beside the asset).
    #[arg(long, value_name = "EDITED_ASSET")]
    pub out: Option<PathBuf>,
}

pub fn run(args: &StudioArgs) -> Result<()> {
    let options = skelgs_studio::Options {
        asset: args.asset.clone(),
        dataset: args.dataset.clone(),
        host: args.host,
        port: args.port,
        out: args.out.clone(),
    };
    let studio = Arc::new(skelgs_studio::open(&options)?);
    if !args.host.is_loopback() {
        tracing::warn!(
            "serving on {} (not loopback): anyone who can reach it and has the token can edit and save; prefer SSH port forwarding",
            args.host
        );
    }
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        let listener = skelgs_studio::server::bind(&options).await?;
        let addr = listener.local_addr()?;
        println!("skelgs studio: open {}", studio.url(addr));
        if args.host.is_loopback() {
            println!(
                "from another machine: ssh -L {port}:localhost:{port} THIS_HOST, then open http://localhost:{port}/",
                port = addr.port()
            );
        }
        println!("saves go to {}; Ctrl+C stops the server", studio.out.display());
        skelgs_studio::serve(listener, studio).await
    })
}
