//! The COW testbed's plumbing: network namespaces, veths, a bridge, HTB
//! shaping, cgroup v1 CPU quotas and the daemon processes, all made by
//! shelling out to `ip` and `tc` and writing cgroup files, and all removed
//! again by [`Testbed::teardown`] (also run on drop, so an error, a panic
//! unwinding or the signal handling in `bench_cow` leaves nothing behind).
//!
//! Layout (S picked free per run, `T` = `paravol-cow-<pid>`):
//! - namespace `T-sw` holds bridge `br0` and one port per host;
//! - namespace `T-hI` (I = 1..n) is workstation I, `eth0` at 10.78.S.(10+I),
//!   shaped by HTB to the link rate on `eth0` (host to switch) and on its
//!   switch port (switch to host);
//! - the coordinator stays in the root namespace on veth `pvc<pid>` at
//!   10.78.S.1, unshaped (the display host), so the bench reaches it
//!   directly; the namespaces have no other route, so nothing leaves;
//! - cgroup `/sys/fs/cgroup/cpu/T/wsI` caps workstation I at
//!   `quota × period`, `T/coordinator` has no cap (it only counts).
//!
//! Invariants:
//! - every name made here carries the tag, so [`sweep_stale`] can remove
//!   what a killed run (SIGKILL) left, by tags whose process is gone;
//! - every process started here is a child in a cgroup of the tag, and is
//!   killed (then reaped) before its cgroup is removed.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result, bail};

/// Where the cgroup v1 CPU controller is mounted.
pub const CGROUP_CPU: &str = "/sys/fs/cgroup/cpu";
/// Where the cgroup v1 CPU accounting controller is mounted (optional:
/// it tells how much CPU each workstation really got).
pub const CGROUP_CPUACCT: &str = "/sys/fs/cgroup/cpuacct";
/// Every name this module makes starts with this.
pub const PREFIX: &str = "paravol-cow-";
/// The first two octets of the testbed's subnets.
const NET: &str = "10.78";
/// The workers' ports inside their namespaces.
const GRPC_PORT: u16 = 7701;
const QUIC_PORT: u16 = 7702;
const HTTP_PORT: u16 = 7703;

/// What to build.
#[derive(Debug, Clone)]
pub struct Spec {
    /// Workstations.
    pub hosts: u32,
    /// Cores each may use.
    pub quota_cores: f64,
    /// The CFS period, µs (the quota is refilled this often; a short one
    /// keeps a throttled workstation from going deaf for long).
    pub period_us: u32,
    /// Link rate, Mbit/s.
    pub link_mbit: u32,
    /// The paravol executable.
    pub exe: PathBuf,
    /// The daemons' data root.
    pub data_root: PathBuf,
    /// Logs, certificates and state.
    pub dir: PathBuf,
}

/// A running testbed.
#[derive(Debug)]
pub struct Testbed {
    /// `paravol-cow-<pid>`.
    pub tag: String,
    /// The coordinator's https URL.
    pub url: String,
    /// The coordinator's `/metrics` base (http://addr).
    pub dashboard: String,
    /// How the bench reaches the coordinator.
    pub access: super::super::cluster::Access,
    spec: Spec,
    subnet: u8,
    root_veth: String,
    children: Vec<(String, Child)>,
    torn_down: bool,
}

/// Checks what the testbed needs, with errors that say what is missing.
pub fn preflight() -> Result<()> {
    let status =
        std::fs::read_to_string("/proc/self/status").context("reading /proc/self/status")?;
    let uid = status
        .lines()
        .find_map(|l| l.strip_prefix("Uid:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .unwrap_or("?");
    if uid != "0" {
        bail!(
            "paravol bench cow must run as root (effective uid {uid}): it makes network namespaces, veths, a bridge, HTB qdiscs and cgroups"
        );
    }
    for (tool, arg, package) in [("ip", "-V", "iproute2"), ("tc", "-V", "iproute2")] {
        match Command::new(tool).arg(arg).output() {
            Ok(o) if o.status.success() => {}
            _ => bail!(
                "`{tool}` is missing or does not run: install {package} (apt-get install -y {package})"
            ),
        }
    }
    let quota = Path::new(CGROUP_CPU).join("cpu.cfs_quota_us");
    if !quota.exists() {
        bail!(
            "the cgroup v1 cpu controller is not mounted at {CGROUP_CPU} ({} is missing): mount it (mount -t cgroup -o cpu cgroup {CGROUP_CPU}) or run on a host with cgroup v1",
            quota.display()
        );
    }
    Ok(())
}

fn run(args: &[&str]) -> Result<String> {
    let out = Command::new(args[0])
        .args(&args[1..])
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("running {}", args.join(" ")))?;
    if !out.status.success() {
        bail!(
            "`{}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Runs a command whose failure does not matter (teardown of what may be
/// gone already).
fn try_run(args: &[&str]) {
    let _ = Command::new(args[0])
        .args(&args[1..])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
}

fn namespaces() -> Vec<String> {
    run(&["ip", "netns", "list"])
        .unwrap_or_default()
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

/// Everything a tag owns that still exists: namespaces, the root veth,
/// the cgroup directory (for the tests and the report after teardown).
pub fn leftovers(tag: &str) -> Vec<String> {
    let mut left: Vec<String> = namespaces()
        .into_iter()
        .filter(|n| n.starts_with(&format!("{tag}-")))
        .map(|n| format!("namespace {n}"))
        .collect();
    if let Some(pid) = tag.strip_prefix(PREFIX) {
        let veth = format!("pvc{pid}");
        if Path::new("/sys/class/net").join(&veth).exists() {
            left.push(format!("veth {veth}"));
        }
    }
    for root in [CGROUP_CPU, CGROUP_CPUACCT] {
        let cg = Path::new(root).join(tag);
        if cg.exists() {
            left.push(format!("cgroup {}", cg.display()));
        }
    }
    left
}

/// Removes what runs whose process is gone left behind (a SIGKILLed bench
/// cannot clean up). Returns the tags removed.
pub fn sweep_stale() -> Vec<String> {
    let mut tags: Vec<String> = namespaces()
        .iter()
        .filter_map(|n| n.strip_prefix(PREFIX))
        .filter_map(|rest| rest.split('-').next())
        .map(|pid| format!("{PREFIX}{pid}"))
        .collect();
    for root in [CGROUP_CPU, CGROUP_CPUACCT] {
        for e in std::fs::read_dir(root).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(PREFIX) {
                tags.push(name);
            }
        }
    }
    tags.sort();
    tags.dedup();
    let mut removed = Vec::new();
    for tag in tags {
        let alive = tag
            .strip_prefix(PREFIX)
            .and_then(|pid| pid.parse::<u32>().ok())
            .is_some_and(|pid| Path::new("/proc").join(pid.to_string()).exists());
        if !alive {
            teardown_tag(&tag, &mut Vec::new());
            removed.push(tag);
        }
    }
    removed
}

/// Kills every process in the tag's cgroups, then removes namespaces,
/// the root veth and the cgroups. Idempotent.
fn teardown_tag(tag: &str, children: &mut Vec<(String, Child)>) {
    for (_, c) in children.iter_mut() {
        let _ = c.kill();
    }
    for (_, c) in children.iter_mut() {
        let _ = c.wait();
    }
    children.clear();
    let cg = Path::new(CGROUP_CPU).join(tag);
    // Strays (a process a child started, or the children of a killed
    // run): whatever is still in the tag's cgroups.
    for _ in 0..50 {
        let mut pids = Vec::new();
        if let Ok(dir) = std::fs::read_dir(&cg) {
            for e in dir.flatten() {
                if e.path().is_dir()
                    && let Ok(text) = std::fs::read_to_string(e.path().join("cgroup.procs"))
                {
                    pids.extend(text.lines().map(str::to_string));
                }
            }
        }
        if pids.is_empty() {
            break;
        }
        for pid in &pids {
            try_run(&["kill", "-9", pid]);
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    for n in namespaces() {
        if n.starts_with(&format!("{tag}-")) {
            try_run(&["ip", "netns", "del", &n]);
        }
    }
    if let Some(pid) = tag.strip_prefix(PREFIX) {
        try_run(&["ip", "link", "del", &format!("pvc{pid}")]);
    }
    for root in [CGROUP_CPU, CGROUP_CPUACCT] {
        let cg = Path::new(root).join(tag);
        if let Ok(dir) = std::fs::read_dir(&cg) {
            for e in dir.flatten() {
                if e.path().is_dir() {
                    let _ = std::fs::remove_dir(e.path());
                }
            }
        }
        let _ = std::fs::remove_dir(&cg);
    }
}

/// A /24 under 10.78 that no address of the root namespace uses.
fn free_subnet() -> Result<u8> {
    let addrs = run(&["ip", "-4", "-o", "addr", "show"])?;
    (0..=255u8)
        .find(|s| !addrs.contains(&format!(" {NET}.{s}.")))
        .context("every 10.78.S.0/24 is in use")
}

impl Testbed {
    /// Builds the network and the cgroups, starts the coordinator and the
    /// workers; returns once the coordinator listens (the caller waits for
    /// the workers to register).
    pub fn up(spec: Spec) -> Result<Testbed> {
        let tag = format!("{PREFIX}{}", std::process::id());
        let mut bed = Testbed {
            root_veth: format!("pvc{}", std::process::id()),
            tag,
            url: String::new(),
            dashboard: String::new(),
            access: Default::default(),
            subnet: free_subnet()?,
            spec,
            children: Vec::new(),
            torn_down: false,
        };
        // On an error half-way, drop tears down what was made.
        bed.make_network()?;
        bed.make_cgroups()?;
        bed.start_daemons()?;
        Ok(bed)
    }

    fn ns(&self, name: &str) -> String {
        format!("{}-{name}", self.tag)
    }

    fn ip_of(&self, host: u32) -> String {
        format!("{NET}.{}.{}", self.subnet, 10 + host)
    }

    fn coordinator_ip(&self) -> String {
        format!("{NET}.{}.1", self.subnet)
    }

    fn make_network(&self) -> Result<()> {
        let sw = self.ns("sw");
        run(&["ip", "netns", "add", &sw])?;
        run(&["ip", "-n", &sw, "link", "set", "lo", "up"])?;
        run(&["ip", "-n", &sw, "link", "add", "br0", "type", "bridge"])?;
        run(&["ip", "-n", &sw, "link", "set", "br0", "up"])?;
        // The coordinator's veth: root namespace to the switch, unshaped.
        run(&[
            "ip",
            "link",
            "add",
            &self.root_veth,
            "type",
            "veth",
            "peer",
            "name",
            "pc",
            "netns",
            &sw,
        ])?;
        run(&["ip", "-n", &sw, "link", "set", "pc", "master", "br0", "up"])?;
        let cidr = format!("{}/24", self.coordinator_ip());
        run(&["ip", "addr", "add", &cidr, "dev", &self.root_veth])?;
        run(&["ip", "link", "set", &self.root_veth, "up"])?;
        for i in 1..=self.spec.hosts {
            let h = self.ns(&format!("h{i}"));
            let port = format!("p{i}");
            run(&["ip", "netns", "add", &h])?;
            run(&["ip", "-n", &h, "link", "set", "lo", "up"])?;
            run(&[
                "ip", "link", "add", "eth0", "netns", &h, "type", "veth", "peer", "name", &port,
                "netns", &sw,
            ])?;
            run(&["ip", "-n", &sw, "link", "set", &port, "master", "br0", "up"])?;
            let cidr = format!("{}/24", self.ip_of(i));
            run(&["ip", "-n", &h, "addr", "add", &cidr, "dev", "eth0"])?;
            run(&["ip", "-n", &h, "link", "set", "eth0", "up"])?;
        }
        self.shape(self.spec.link_mbit)?;
        Ok(())
    }

    /// Shapes every workstation's link, both ways, to `mbit`.
    pub fn shape(&self, mbit: u32) -> Result<()> {
        let sw = self.ns("sw");
        for i in 1..=self.spec.hosts {
            shape_dev(&self.ns(&format!("h{i}")), "eth0", mbit)?;
            shape_dev(&sw, &format!("p{i}"), mbit)?;
        }
        Ok(())
    }

    fn make_cgroups(&self) -> Result<()> {
        let root = Path::new(CGROUP_CPU).join(&self.tag);
        let write = |path: PathBuf, v: String| {
            std::fs::write(&path, &v).with_context(|| format!("writing {v} to {}", path.display()))
        };
        std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
        let coord = root.join("coordinator");
        std::fs::create_dir_all(&coord).with_context(|| format!("creating {}", coord.display()))?;
        let quota = (self.spec.quota_cores * f64::from(self.spec.period_us)).round() as u64;
        if quota < 1000 {
            bail!(
                "a quota of {} cores over a {} µs period is {quota} µs; the kernel needs at least 1000",
                self.spec.quota_cores,
                self.spec.period_us
            );
        }
        for i in 1..=self.spec.hosts {
            let d = root.join(format!("ws{i}"));
            std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
            write(d.join("cpu.cfs_period_us"), self.spec.period_us.to_string())?;
            write(d.join("cpu.cfs_quota_us"), quota.to_string())?;
        }
        if self.accounting() {
            let acct = Path::new(CGROUP_CPUACCT).join(&self.tag);
            for i in 1..=self.spec.hosts {
                let d = acct.join(format!("ws{i}"));
                std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
            }
            let d = acct.join("coordinator");
            std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        }
        Ok(())
    }

    fn accounting(&self) -> bool {
        Path::new(CGROUP_CPUACCT).join("cpuacct.usage").exists()
    }

    /// CPU time the workstations have used so far, summed, in seconds
    /// (`None` without the cpuacct controller).
    pub fn cpu_seconds(&self) -> Option<f64> {
        if !self.accounting() {
            return None;
        }
        let acct = Path::new(CGROUP_CPUACCT).join(&self.tag);
        let mut ns = 0u64;
        for i in 1..=self.spec.hosts {
            let text =
                std::fs::read_to_string(acct.join(format!("ws{i}")).join("cpuacct.usage")).ok()?;
            ns += text.trim().parse::<u64>().ok()?;
        }
        Some(ns as f64 / 1e9)
    }

    /// Starts `argv` with its stderr in `log`, inside cgroup `group` (the
    /// shell writes its own pid into the cgroup, then execs: the daemon
    /// is in the cgroup from its first instruction, and is the child).
    fn spawn(
        &mut self,
        name: &str,
        group: &str,
        argv: &[String],
        stdout: Stdio,
    ) -> Result<&mut Child> {
        let procs = Path::new(CGROUP_CPU)
            .join(&self.tag)
            .join(group)
            .join("cgroup.procs");
        let acct = if self.accounting() {
            Path::new(CGROUP_CPUACCT)
                .join(&self.tag)
                .join(group)
                .join("cgroup.procs")
        } else {
            PathBuf::new()
        };
        let log_path = self.spec.dir.join(format!("{name}.log"));
        let log = std::fs::File::create(&log_path)
            .with_context(|| format!("creating {}", log_path.display()))?;
        let child = Command::new("sh")
            .arg("-c")
            .arg("echo $$ > \"$0\" && { [ -z \"$1\" ] || echo $$ > \"$1\"; } && shift && exec \"$@\"")
            .arg(&procs)
            .arg(&acct)
            .args(argv)
            .env("PARAVOL_LOG", "info")
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(log)
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        self.children.push((name.to_string(), child));
        Ok(&mut self.children.last_mut().expect("invariant: just pushed").1)
    }

    fn start_daemons(&mut self) -> Result<()> {
        use paravol_daemon::tls;
        let dir = self.spec.dir.clone();
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let pki = dir.join("tls");
        let ca = tls::Ca::init(&pki).context("making the testbed's cluster CA")?;
        let (cert, key) = ca
            .issue(
                "coordinator",
                tls::Role::Coordinator,
                &[self.coordinator_ip()],
            )?
            .write_to(&pki, "coordinator")?;
        let user = ca.issue("cow-bench", tls::Role::User, &[])?;
        let join_token = pki.join("join_token");
        tls::write(&join_token, &tls::random_token()?, true)?;
        let s = |p: &Path| p.to_string_lossy().into_owned();
        let exe = s(&self.spec.exe);
        let data_root = s(&self.spec.data_root);
        let ip = self.coordinator_ip();
        let argv: Vec<String> = vec![
            exe.clone(),
            "coordinator".into(),
            "--listen".into(),
            format!("{ip}:0"),
            "--listen-http".into(),
            format!("{ip}:0"),
            "--print-addr".into(),
            "--lease-ms".into(),
            "5000".into(),
            "--state-dir".into(),
            s(&dir.join("coordinator")),
            "--data-root".into(),
            data_root.clone(),
            "--ca-file".into(),
            s(&pki.join(tls::CA_CERT)),
            "--cert-file".into(),
            s(&cert),
            "--key-file".into(),
            s(&key),
            "--ca-key-file".into(),
            s(&pki.join(tls::CA_KEY)),
            "--join-token-file".into(),
            s(&join_token),
            "--open-reads".into(),
        ];
        let child = self.spawn("coordinator", "coordinator", &argv, Stdio::piped())?;
        let stdout = child.stdout.take().context("the coordinator's stdout")?;
        let mut stdout = BufReader::new(stdout);
        let mut read = |what: &str, prefix: &str| -> Result<String> {
            let mut line = String::new();
            stdout
                .read_line(&mut line)
                .with_context(|| format!("reading the coordinator's {what}"))?;
            line.trim()
                .strip_prefix(prefix)
                .map(str::to_string)
                .with_context(|| {
                    format!(
                        "the coordinator did not start (see {}): {line}",
                        dir.join("coordinator.log").display()
                    )
                })
        };
        let addr = read("address", "listening on ")?;
        self.dashboard = read("dashboard address", "dashboard on ")?
            .trim_end_matches('/')
            .to_string();
        self.url = format!("https://{addr}");
        self.access = super::super::cluster::Access {
            url: self.url.clone(),
            ca_pem: Some(ca.cert_pem().to_string()),
            identity: Some((user.cert_pem, user.key_pem)),
            token: None,
        };
        for i in 1..=self.spec.hosts {
            let wip = self.ip_of(i);
            let argv: Vec<String> = vec![
                "ip".into(),
                "netns".into(),
                "exec".into(),
                self.ns(&format!("h{i}")),
                exe.clone(),
                "worker".into(),
                "--listen-grpc".into(),
                format!("{wip}:{GRPC_PORT}"),
                "--listen-quic".into(),
                format!("{wip}:{QUIC_PORT}"),
                "--listen-http".into(),
                format!("{wip}:{HTTP_PORT}"),
                "--coordinator".into(),
                self.url.clone(),
                "--name".into(),
                format!("ws{i}"),
                "--threads".into(),
                "1".into(),
                "--data-root".into(),
                data_root.clone(),
                "--ca-file".into(),
                s(&pki.join(tls::CA_CERT)),
                "--join-token-file".into(),
                s(&join_token),
                "--state-dir".into(),
                s(&dir.join(format!("ws{i}"))),
            ];
            self.spawn(&format!("ws{i}"), &format!("ws{i}"), &argv, Stdio::null())?;
        }
        Ok(())
    }

    /// Fails if a daemon has exited (with the log to read).
    pub fn check_alive(&mut self) -> Result<()> {
        for (name, c) in &mut self.children {
            if let Ok(Some(status)) = c.try_wait() {
                bail!(
                    "{name} exited ({status}); see {}",
                    self.spec.dir.join(format!("{name}.log")).display()
                );
            }
        }
        Ok(())
    }

    /// Bytes each workstation has sent and received so far, summed
    /// (counted at the switch ports, so everything on the wire: cells,
    /// tiles, heartbeats, TLS and TCP/IP headers).
    pub fn link_bytes(&self) -> Result<(u64, u64)> {
        let text = run(&["ip", "-n", &self.ns("sw"), "-j", "-s", "link", "show"])?;
        let links: serde_json::Value =
            serde_json::from_str(&text).context("parsing `ip -j -s link show`")?;
        let (mut from_hosts, mut to_hosts) = (0u64, 0u64);
        for l in links.as_array().into_iter().flatten() {
            let name = l["ifname"].as_str().unwrap_or("");
            if name.starts_with('p') && name != "pc" {
                from_hosts += l["stats64"]["rx"]["bytes"].as_u64().unwrap_or(0);
                to_hosts += l["stats64"]["tx"]["bytes"].as_u64().unwrap_or(0);
            }
        }
        Ok((from_hosts, to_hosts))
    }

    /// Workstations.
    pub fn hosts(&self) -> u32 {
        self.spec.hosts
    }

    /// Stops every process and removes every namespace, veth and cgroup.
    /// Returns what could not be removed (nothing, normally).
    pub fn teardown(&mut self) -> Vec<String> {
        if !self.torn_down {
            teardown_tag(&self.tag, &mut self.children);
            self.torn_down = true;
        }
        leftovers(&self.tag)
    }
}

impl Drop for Testbed {
    fn drop(&mut self) {
        let left = self.teardown();
        if !left.is_empty() {
            crate::output::note(&format!(
                "testbed teardown left: {} (bench/cow/cleanup.sh removes it)",
                left.join(", ")
            ));
        }
    }
}

/// HTB root with one class at `mbit` and a plain FIFO leaf (the kernel
/// here has no netem, fq or fq_codel). GSO is capped at one frame so HTB
/// meters wire-sized packets rather than 64 KiB super-packets.
fn shape_dev(ns: &str, dev: &str, mbit: u32) -> Result<()> {
    let rate = format!("{mbit}mbit");
    try_run(&[
        "ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root",
    ]);
    let tc = |args: &[&str]| -> Result<String> {
        let mut v = vec!["ip", "netns", "exec", ns, "tc"];
        v.extend_from_slice(args);
        run(&v)
    };
    tc(&[
        "qdisc", "add", "dev", dev, "root", "handle", "1:", "htb", "default", "10",
    ])?;
    tc(&[
        "class", "add", "dev", dev, "parent", "1:", "classid", "1:10", "htb", "rate", &rate,
        "ceil", &rate, "quantum", "1514",
    ])?;
    tc(&[
        "qdisc", "add", "dev", dev, "parent", "1:10", "handle", "10:", "pfifo", "limit", "1000",
    ])?;
    run(&[
        "ip",
        "-n",
        ns,
        "link",
        "set",
        "dev",
        dev,
        "gso_max_size",
        "1514",
    ])?;
    Ok(())
}
