//! `paravol cert`: the cluster CA and node certificates (library code in
//! `paravol_daemon::tls`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use paravol_daemon::tls::{CA_CERT, CA_KEY, Ca, Role};

use crate::output;

/// `paravol cert` subcommands.
#[derive(Debug, Subcommand)]
pub enum CertCommand {
    /// Make a new cluster CA: DIR/ca.pem (give it to every node) and DIR/ca.key (keep it secret).
    Init(InitArgs),
    /// Issue a node certificate signed by the cluster CA: OUT/NAME.pem and OUT/NAME.key.
    Issue(IssueArgs),
}

/// Arguments of `paravol cert init`.
#[derive(Debug, Args)]
pub struct InitArgs {
    /// Directory for ca.pem and ca.key (an existing CA key is never replaced).
    #[arg(long)]
    pub dir: PathBuf,
}

/// Arguments of `paravol cert issue`.
#[derive(Debug, Args)]
pub struct IssueArgs {
    /// The CA directory (ca.pem, ca.key).
    #[arg(long)]
    pub ca: PathBuf,
    /// The node's name (lower-case DNS label); also its certificate's DNS name.
    #[arg(long)]
    pub name: String,
    /// worker, coordinator or user.
    #[arg(long)]
    pub role: String,
    /// Where to write NAME.pem and NAME.key.
    #[arg(long)]
    pub out: PathBuf,
    /// More names or IP addresses the node is reached by (repeatable): a
    /// coordinator needs the host in the workers' `https://HOST:PORT`.
    /// A coordinator certificate always includes localhost and 127.0.0.1.
    #[arg(long)]
    pub san: Vec<String>,
}

/// Runs `paravol cert`.
pub fn run(cmd: CertCommand) -> Result<()> {
    match cmd {
        CertCommand::Init(a) => {
            Ca::init(&a.dir).context("making the cluster CA")?;
            output::line(&format!(
                "cluster CA: {} (copy to every node) and {} (secret: keep it on the coordinator or offline)",
                a.dir.join(CA_CERT).display(),
                a.dir.join(CA_KEY).display()
            ));
        }
        CertCommand::Issue(a) => {
            let role = Role::parse(&a.role)?;
            let ca = Ca::load(&a.ca).context("loading the cluster CA")?;
            let mut sans = a.san.clone();
            if role == Role::Coordinator {
                for s in ["localhost", "127.0.0.1"] {
                    if !sans.iter().any(|x| x == s) {
                        sans.push(s.to_string());
                    }
                }
            }
            let issued = ca.issue(&a.name, role, &sans)?;
            let (cert, key) = issued.write_to(&a.out, &a.name)?;
            output::line(&format!(
                "{} certificate for {}: {} and {} (secret)",
                role.name(),
                a.name,
                cert.display(),
                key.display()
            ));
        }
    }
    Ok(())
}
