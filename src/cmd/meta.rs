//! `paravol completions SHELL` and `paravol man`: generated from the same
//! clap definitions that parse the command line, so they never drift from it.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, CommandFactory};

use super::Cli;
use crate::output;

/// Arguments of `paravol completions`.
#[derive(Debug, Args)]
pub struct CompletionsArgs {
    /// The shell. Install e.g. with
    /// `paravol completions bash > ~/.local/share/bash-completion/completions/paravol`.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

/// Arguments of `paravol man`.
#[derive(Debug, Args)]
pub struct ManArgs {
    /// Write paravol.1 and one page per command (paravol-submit.1, ...) into
    /// this directory instead of printing paravol.1.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
}

/// Runs `paravol completions`.
pub fn completions(args: &CompletionsArgs) -> Result<()> {
    let mut cmd = Cli::command();
    let mut buf = Vec::new();
    clap_complete::generate(args.shell, &mut cmd, "paravol", &mut buf);
    output::raw(&String::from_utf8(buf).context("the completion script is not UTF-8")?);
    Ok(())
}

/// Runs `paravol man`.
pub fn man(args: &ManArgs) -> Result<()> {
    let cmd = Cli::command();
    match &args.out_dir {
        Some(dir) => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            clap_mangen::generate_to(cmd, dir)
                .with_context(|| format!("writing the man pages into {}", dir.display()))?;
            output::line(&format!("man pages in {}", dir.display()));
        }
        None => {
            let mut buf = Vec::new();
            clap_mangen::Man::new(cmd)
                .render(&mut buf)
                .context("rendering the man page")?;
            output::raw(&String::from_utf8(buf).context("the man page is not UTF-8")?);
        }
    }
    Ok(())
}
