//! `cotbus`: the supervisor and user CLI (the subcommands are in `cmd/`).
//!
//! Exit codes: 0 success; 1 a command failed (the message says what and where); 2 bad usage
//! (clap's own code for unknown flags and malformed values).

use clap::Parser;
use cotbus_supervisor::cmd::Cli;
use std::process::ExitCode;

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("COTBUS_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    match Cli::parse().command.run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cotbus: {e:#}");
            ExitCode::from(1)
        }
    }
}
