//! The `robust-wam` binary: parses the command line and dispatches to [`robust_wam::commands`].

use clap::Parser;
use robust_wam::commands::Cli;

fn main() {
    let cli = Cli::parse();
    if let Err(err) = cli.run() {
        // Print the whole cause chain, as ripgrep does.
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}
