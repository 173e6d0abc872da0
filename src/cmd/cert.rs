//! `paravol cert`: the cluster CA and node certificates (library code in
//! `paravol_daemon::tls`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use paravol_daemon::pin::CaPin;
use paravol_daemon::tls::{CA_CERT, CA_KEY, Ca, Role};

use crate::output;

/// `paravol cert` subcommands.
#[derive(Debug, Subcommand)]
pub enum CertCommand {
    /// Make a new cluster CA: DIR/ca.pem (give it to every node) and DIR/ca.key (keep it secret).
    Init(InitArgs),
    /// Issue a node certificate signed by the cluster CA: OUT/NAME.pem and OUT/NAME.key.
    Issue(IssueArgs),
    /// Print the CA's hash (sha256:…, of its public key) that workers pin with --ca-cert-hash.
    Hash(HashArgs),
}

/// Arguments of `paravol cert hash`.
#[derive(Debug, Args)]
pub struct HashArgs {
    /// The CA directory (its ca.pem), or a CA certificate file.
    #[arg(long)]
    pub ca: PathBuf,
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
            let ca = Ca::init(&a.dir).context("making the cluster CA")?;
            let pin = CaPin::of_pem(ca.cert_pem()).map_err(anyhow::Error::msg)?;
            output::line(&format!(
                "cluster CA: {} (copy to every node) and {} (secret: keep it on the coordinator or offline)",
                a.dir.join(CA_CERT).display(),
                a.dir.join(CA_KEY).display()
            ));
            output::line(&format!("CA hash: {pin}"));
            output::line(&format!(
                "join a worker without copying ca.pem: paravol worker --coordinator https://COORDINATOR:7700 --join-token-file TOKEN_FILE --ca-cert-hash {pin}"
            ));
        }
        CertCommand::Hash(a) => {
            let file = if a.ca.is_dir() {
                a.ca.join(CA_CERT)
            } else {
                a.ca.clone()
            };
            let pem = paravol_daemon::tls::read(&file)?;
            let pin =
                CaPin::of_pem(&pem).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
            output::line(&pin.to_string());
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
