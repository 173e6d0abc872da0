//! Command-line interface: argument types and dispatch.

mod access;
mod bench;
mod bench_accuracy;
mod bench_cluster;
mod bench_cow;
mod cert;
mod check;
mod cluster;
mod convert;
mod demo;
pub mod exit;
mod health;
mod info;
mod input;
mod meta;
mod render;
mod sim;
mod workers;

use clap::{Parser, Subcommand};

/// paravol: a parallel volume renderer for clusters of workstations.
#[derive(Debug, Parser)]
#[command(name = "paravol", version, about, long_about = None)]
pub struct Cli {
    /// More log output (debug level).
    #[arg(short, long, global = true)]
    pub verbose: bool,
    /// When to colour the logs (`auto`: on a terminal, unless NO_COLOR is set).
    #[arg(long, global = true, value_enum, default_value_t = crate::output::ColorChoice::Auto)]
    pub color: crate::output::ColorChoice,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a scene or a volume file to PNG frames and an animated GIF, in one process.
    Render(render::RenderArgs),
    /// Validate a job file without a coordinator and print the resolved job.
    Check(check::CheckArgs),
    /// Print a volume file's dims, voxel type, spacing, value range and checksum.
    Info(info::InfoArgs),
    /// Convert a volume file (or a scene) into the bricked store (.pvs).
    Convert(convert::ConvertArgs),
    /// Benchmarks that print figures.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// The simulated cluster: one run, calibration, the seed's figures.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// A coordinator and four workers on loopback render the capsid rotation.
    Demo(demo::DemoArgs),
    /// Run a worker daemon.
    Worker(cluster::WorkerArgs),
    /// Run the coordinator daemon.
    Coordinator(cluster::CoordinatorArgs),
    /// Submit an animation job and follow it (progress, ETA), downloading the frames.
    Submit(cluster::SubmitArgs),
    /// Follow a job.
    Watch(cluster::WatchArgs),
    /// List jobs.
    Jobs(cluster::ListArgs),
    /// List live workers and their counters (`--watch`: a refreshing table).
    Workers(workers::WorkersArgs),
    /// Cancel a job.
    Cancel(cluster::CancelArgs),
    /// Ask a coordinator or worker whether it is SERVING (exit 0) or not.
    Health(health::HealthArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    Completions(meta::CompletionsArgs),
    /// Print the man page (roff) of paravol and its commands.
    Man(meta::ManArgs),
    /// The cluster CA and node certificates (mutual TLS on every link).
    #[command(subcommand)]
    Cert(cert::CertCommand),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Render(args) => render::run(args),
        Command::Check(args) => check::run(&args),
        Command::Info(args) => info::run(args),
        Command::Convert(args) => convert::run(args),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Sim(cmd) => sim::run(cmd),
        Command::Demo(args) => demo::run(args),
        Command::Worker(args) => cluster::worker(args),
        Command::Coordinator(args) => cluster::coordinator(args),
        Command::Submit(args) => cluster::submit(args),
        Command::Watch(args) => cluster::watch(args),
        Command::Jobs(args) => cluster::jobs(args),
        Command::Workers(args) => workers::run(args),
        Command::Cancel(args) => cluster::cancel(args),
        Command::Health(args) => health::run(&args),
        Command::Completions(args) => meta::completions(&args),
        Command::Man(args) => meta::man(&args),
        Command::Cert(cmd) => cert::run(cmd),
    }
}
