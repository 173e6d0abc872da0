//! Program output and log setup for the `paravol` binary.
//!
//! Logs go through `tracing` to stderr. A command's *result* (a summary, the
//! `info` report, JSON for scripts) is program output, not a log line, and
//! goes to stdout through [`line`]; this is the one place allowed to print.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use tracing_subscriber::EnvFilter;

/// Installs the log subscriber: `PARAVOL_LOG` or `RUST_LOG` filter, else
/// `info` (or `debug` with `-v`).
pub fn init_tracing(verbose: bool) {
    let default = if verbose { "debug" } else { "info" };
    let filter = std::env::var("PARAVOL_LOG")
        .or_else(|_| std::env::var("RUST_LOG"))
        .unwrap_or_else(|_| default.to_string());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::new(filter))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .try_init();
}

/// Prints one line of program output to stdout.
pub fn line(text: &str) {
    println!("{text}");
}

/// Prints a fatal error with its causes to stderr.
pub fn error(err: &anyhow::Error) {
    eprintln!("error: {err}");
    for cause in err.chain().skip(1) {
        eprintln!("  caused by: {cause}");
    }
}
