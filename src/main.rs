//! `paravol`: one binary for every role. This file parses arguments and
//! dispatches; each command lives in `cmd/`. The exit status of an error
//! is the one its [`cmd::exit::Exit`] names (docs/cli.md has the table).

mod chart;
mod cmd;
mod output;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = cmd::Cli::parse();
    output::init_tracing(cli.verbose, cli.color);
    match cmd::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            output::error(&err);
            ExitCode::from(cmd::exit::status(&err))
        }
    }
}
