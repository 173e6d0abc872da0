//! Program output and log setup for the `paravol` binary.
//!
//! Logs go through `tracing` to stderr: text, or one JSON object per line
//! with `PARAVOL_LOG_FORMAT=json` (for the daemons under a log collector).
//! A command's *result* (a summary, the `info` report, JSON for scripts) is
//! program output, not a log line, and goes to stdout through [`line`];
//! this is the one place allowed to print.
//!
//! Invariants:
//! - colour (ANSI escapes in logs) follows `--color`; with `auto`, only on
//!   a terminal and never when `NO_COLOR` is set to a non-empty value;
//! - a closed stdout (`paravol info x | head -0`) ends the program quietly
//!   with status 0, never a panic;
//! - a fatal error prints one line per distinct cause, and an error that
//!   carries an exit status ([`crate::cmd::exit::Exit`]) prints one line.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::io::{IsTerminal, Write};

use tracing_subscriber::EnvFilter;

use crate::cmd::exit;

/// `--color`: when to use ANSI colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ColorChoice {
    /// On a terminal, unless `NO_COLOR` is set.
    #[default]
    Auto,
    /// Always.
    Always,
    /// Never.
    Never,
}

fn decide_color(choice: ColorChoice) -> bool {
    match choice {
        ColorChoice::Always => true,
        ColorChoice::Never => false,
        ColorChoice::Auto => {
            let no_color = std::env::var_os("NO_COLOR").is_some_and(|v| !v.is_empty());
            !no_color && std::io::stderr().is_terminal()
        }
    }
}

/// Installs the log subscriber: `PARAVOL_LOG` or `RUST_LOG` filter, else
/// `info` (or `debug` with `-v`); JSON lines with `PARAVOL_LOG_FORMAT=json`.
pub fn init_tracing(verbose: bool, choice: ColorChoice) {
    let ansi = decide_color(choice);
    let default = if verbose { "debug" } else { "info" };
    let filter = std::env::var("PARAVOL_LOG")
        .or_else(|_| std::env::var("RUST_LOG"))
        .unwrap_or_else(|_| default.to_string());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::new(filter))
        .with_writer(std::io::stderr)
        .with_target(false);
    let json = std::env::var("PARAVOL_LOG_FORMAT").is_ok_and(|f| f.eq_ignore_ascii_case("json"));
    let _ = if json {
        builder
            .json()
            .with_ansi(false)
            .flatten_event(true)
            .with_current_span(false)
            .try_init()
    } else {
        builder.with_ansi(ansi).try_init()
    };
}

/// Prints one line of program output to stdout; a closed stdout ends the
/// program quietly.
pub fn line(text: &str) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = writeln!(out, "{text}").and_then(|()| out.flush()) {
        quiet_exit_on_closed(&e);
    }
}

/// Prints `text` to stdout without a newline and flushes (a refreshing
/// view's frame).
pub fn raw(text: &str) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = write!(out, "{text}").and_then(|()| out.flush()) {
        quiet_exit_on_closed(&e);
    }
}

fn quiet_exit_on_closed(e: &std::io::Error) {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        std::process::exit(0);
    }
    // Any other write error on stdout (a full disk): say so once.
    let _ = writeln!(std::io::stderr(), "error: writing to stdout: {e}");
    std::process::exit(1);
}

/// Prints a progress or status note to stderr (where a terminal shows a
/// progress bar instead).
pub fn note(text: &str) {
    let _ = writeln!(std::io::stderr(), "{text}");
}

/// Prints a fatal error to stderr: one line for an error with an exit
/// status, else the error and each distinct cause.
pub fn error(err: &anyhow::Error) {
    let mut stderr = std::io::stderr().lock();
    if let Some(e) = exit::exit_of(err) {
        let _ = writeln!(stderr, "error: {e}");
        return;
    }
    let causes = exit::distinct_causes(err);
    let mut causes = causes.iter();
    if let Some(first) = causes.next() {
        let _ = writeln!(stderr, "error: {first}");
    }
    for cause in causes {
        let _ = writeln!(stderr, "  caused by: {cause}");
    }
}
