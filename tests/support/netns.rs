//! Several machines on one Linux box, for end-to-end tests of agents on separate hosts.
//!
//! A [`Lab`] is a Linux bridge in the root network namespace (the coordinator's
//! "machine", address `.1`) and one network namespace per emulated host, joined to the
//! bridge by a veth pair (host `k` has address `.(k+2)` on its `eth0`, and `lo` up).
//! There is no default route in a host: it reaches the coordinator and the other hosts
//! on its /24 and nothing else.
//!
//! Each [`Lab::command`] runs its program in the host's network namespace and in a
//! mount namespace of its own, with a fresh tmpfs on `/dev/shm` and on `/tmp/iceoryx2`,
//! so iceoryx2 objects made on one host are invisible to the coordinator and to the
//! other hosts, and what a program leaves behind is listed by [`Lab::leftovers`]. The
//! rest of the file system (`/tmp` included, where the binaries under test may live) is
//! shared with the test. Two commands on the same host do not share `/dev/shm` either.
//!
//! Contract:
//! - [`Lab::new`] needs root, `ip` (iproute2), `unshare` and `setsid` (util-linux);
//!   without them, or when any step fails, it undoes what it made and returns an error
//!   naming what is missing or the command that failed with its stderr.
//! - Names (namespaces, bridge, veths) start with [`Lab::prefix`], made of the tag, the
//!   pid and a per-process counter; each is at most 15 bytes (`IFNAMSIZ - 1`). The /24
//!   is `10.a.b.0/24`, chosen from the pid and counter among those that overlap no
//!   route of the root namespace (labs of every process see each other's bridges
//!   there), under a lock file so that parallel test processes do not pick the same.
//! - Dropping the lab kills (SIGKILL) every process left in its namespaces and deletes
//!   its veths, bridge, namespaces and temporary folder; it never panics.
//! - A host index `k` must be below [`Lab::hosts`]: methods panic otherwise, as a slice
//!   index would, since that is a bug in the test rather than in the machine.
//! - Host-to-coordinator traffic never crosses the bridge's forwarding path; host-to-host
//!   traffic does, so on a box with `br_netfilter` loaded and an iptables FORWARD policy
//!   of DROP (as Docker sets) it is filtered by the firewall, not by the lab.

use std::fs;
use std::io::ErrorKind;
use std::net::Ipv4Addr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Most hosts a /24 holds once `.0`, the bridge's `.1` and the broadcast `.255` are out.
pub const MAX_HOSTS: usize = 253;

/// How long [`Lab::leftovers`] waits for a listing whose program has exited.
const LISTING_WAIT: Duration = Duration::from_secs(10);

/// How long a link may take to forward after being brought up.
const LINK_WAIT: Duration = Duration::from_secs(5);

/// Labs made by this process so far (the counter in their names).
static LABS: AtomicUsize = AtomicUsize::new(0);

/// Runs as `sh -c MAIN sh WATCH STEM LEFT PROGRAM ARGS...` after `ip netns exec` and
/// `unshare --mount`: mounts the private tmpfs, starts the watcher, then becomes the
/// program (`exec`), so the spawned child's pid is the program's, signals sent to it
/// reach the program alone and its exit status is the program's. The program inherits
/// the write end of a FIFO on fd 9; the watcher sees end-of-file when the program and
/// everything that inherited fd 9 have exited, however they died.
const MAIN: &str = r#"watch=$1 stem=$2 left=$3
shift 3
fail() { echo "netns lab: $1 failed" >&2; exit 125; }
mkdir -p /tmp/iceoryx2 || fail "mkdir -p /tmp/iceoryx2"
mount -t tmpfs tmpfs /dev/shm || fail "mount -t tmpfs tmpfs /dev/shm"
mount -t tmpfs tmpfs /tmp/iceoryx2 || fail "mount -t tmpfs tmpfs /tmp/iceoryx2"
mkfifo "$stem.fifo" || fail "mkfifo $stem.fifo"
setsid sh -c "$watch" watch "$stem" "$left" </dev/null >/dev/null 2>&1 &
exec 9>"$stem.fifo"
rm -f "$stem.fifo"
echo $$ >"$stem.pid"
exec "$@"
"#;

/// The watcher, `sh -c WATCH watch STEM LEFT`, in its own session (a signal to the
/// program's process group does not reach it) and ignoring the polite signals: it
/// waits for end-of-file on the FIFO, then writes every non-directory under the
/// private `/dev/shm` and `/tmp/iceoryx2` to `LEFT` (atomically, by rename).
const WATCH: &str = r#"trap '' HUP INT QUIT TERM
echo $$ >"$1.watcher"
exec 8<"$1.fifo"
cat <&8 >/dev/null
exec 8<&-
find /dev/shm /tmp/iceoryx2 -mindepth 1 ! -type d >"$1.tmp" 2>/dev/null
mv -f "$1.tmp" "$2"
: >"$1.done"
"#;

/// A lab of emulated machines: a bridge in the root namespace (the coordinator's) and
/// one network namespace per host, each joined to the bridge by a veth pair.
#[derive(Debug)]
pub struct Lab {
    prefix: String,
    hosts: usize,
    /// `10.a.b`, once chosen.
    net: Option<[u8; 3]>,
    ip: PathBuf,
    dir: Option<PathBuf>,
    bridge: Option<String>,
    /// Root-namespace ends of the veth pairs made so far, by host.
    veths: Vec<String>,
    /// Namespaces made so far, by host.
    namespaces: Vec<String>,
    commands: AtomicUsize,
}

impl Lab {
    /// Creates a lab of `hosts` machines (1 to [`MAX_HOSTS`]). `tag` names it: its
    /// first four ASCII letters or digits, lowercased, start every name it makes.
    ///
    /// Returns when every link is up and its bridge port forwarding. On failure, what
    /// was made is undone and the error says what is missing or which command failed
    /// and with what stderr.
    pub fn new(tag: &str, hosts: usize) -> Result<Lab, String> {
        if !(1..=MAX_HOSTS).contains(&hosts) {
            return Err(format!(
                "netns lab: {hosts} hosts asked, a /24 lab holds 1 to {MAX_HOSTS}"
            ));
        }
        let euid = effective_uid()?;
        if euid != 0 {
            return Err(format!(
                "netns lab: needs root (network namespaces, veths, bridges and mounts), \
                 running as uid {euid}"
            ));
        }
        let ip = find_ip()?;
        for (tool, package) in [("unshare", "util-linux"), ("setsid", "util-linux")] {
            check_tool(tool, package)?;
        }
        let n = LABS.fetch_add(1, Ordering::Relaxed);
        let mut lab = Lab {
            prefix: prefix(tag, std::process::id(), n),
            hosts,
            net: None,
            ip,
            dir: None,
            bridge: None,
            veths: Vec::new(),
            namespaces: Vec::new(),
            commands: AtomicUsize::new(0),
        };
        // On an error `lab` is dropped here, which undoes what was made.
        lab.build(n)?;
        Ok(lab)
    }

    /// Makes the folder, the bridge and the hosts, recording each as it is made.
    fn build(&mut self, n: usize) -> Result<(), String> {
        let dir = std::env::temp_dir().join(format!("coverage-netns-{}", self.prefix));
        // A folder of this name is from a dead process that had our pid.
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).map_err(|e| format!("netns lab: {}: {e}", dir.display()))?;
        self.dir = Some(dir);
        fs::create_dir_all("/tmp/iceoryx2")
            .map_err(|e| format!("netns lab: mkdir -p /tmp/iceoryx2: {e}"))?;

        let bridge = format!("{}br", self.prefix);
        self.ip(&["link", "add", &bridge, "type", "bridge"])?;
        self.bridge = Some(bridge.clone());
        let net = self.claim_subnet(&bridge, n)?;
        self.net = Some(net);
        self.ip(&["link", "set", &bridge, "up"])?;

        for k in 0..self.hosts {
            let ns = format!("{}h{k}", self.prefix);
            self.ip(&["netns", "add", &ns])?;
            self.namespaces.push(ns.clone());
            let veth = format!("{}v{}", self.prefix, base36(k, 1));
            self.ip(&[
                "link", "add", &veth, "type", "veth", "peer", "name", "eth0", "netns", &ns,
            ])?;
            self.veths.push(veth.clone());
            self.ip(&["link", "set", &veth, "master", &bridge])?;
            self.ip(&["link", "set", &veth, "up"])?;
            let addr = format!("{}/24", self.host_ip(k));
            self.ip(&["-n", &ns, "addr", "add", &addr, "dev", "eth0"])?;
            self.ip(&["-n", &ns, "link", "set", "eth0", "up"])?;
            self.ip(&["-n", &ns, "link", "set", "lo", "up"])?;
        }
        for k in 0..self.hosts {
            self.wait_forwarding(k)?;
        }
        Ok(())
    }

    /// Picks a free `10.a.b.0/24` and puts `.1/24` on the bridge, under a lock shared
    /// by every process, so that the next one to look sees it taken.
    fn claim_subnet(&self, bridge: &str, n: usize) -> Result<[u8; 3], String> {
        let lock_path = std::env::temp_dir().join("coverage-netns-lab.lock");
        let lock = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|e| format!("netns lab: {}: {e}", lock_path.display()))?;
        lock.lock()
            .map_err(|e| format!("netns lab: locking {}: {e}", lock_path.display()))?;
        let taken = self.routes()?;
        let start = mix(u64::from(std::process::id()), n as u64);
        let net = (0..1u32 << 16)
            .map(|i| {
                let s = (start.wrapping_add(u64::from(i)) & 0xffff) as u16;
                [10, (s >> 8) as u8, s as u8]
            })
            .find(|&[a, b, c]| {
                let ours = (u32::from(Ipv4Addr::new(a, b, c, 0)), 24);
                !taken.iter().any(|&t| overlaps(t, ours))
            })
            .ok_or("netns lab: every 10.x.y.0/24 overlaps a route of the root namespace")?;
        let addr = format!("{}.{}.{}.1/24", net[0], net[1], net[2]);
        self.ip(&["addr", "add", &addr, "dev", bridge])?;
        drop(lock);
        Ok(net)
    }

    /// The destinations of every IPv4 route of the root namespace, default excepted.
    fn routes(&self) -> Result<Vec<(u32, u8)>, String> {
        let out = self.ip_output(&["-j", "-4", "route", "show", "table", "all"])?;
        let routes: serde_json::Value = serde_json::from_str(&out)
            .map_err(|e| format!("netns lab: `ip -j -4 route show table all`: {e}"))?;
        let mut found = Vec::new();
        for dst in routes
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|r| r["dst"].as_str())
        {
            let (addr, len) = dst.split_once('/').unwrap_or((dst, "32"));
            if let (Ok(addr), Ok(len)) = (addr.parse::<Ipv4Addr>(), len.parse::<u8>()) {
                found.push((u32::from(addr), len.min(32)));
            }
        }
        Ok(found)
    }

    /// Waits until host `k`'s veth has carrier and its bridge port forwards.
    fn wait_forwarding(&self, k: usize) -> Result<(), String> {
        let veth = &self.veths[k];
        let sys = Path::new("/sys/class/net").join(veth);
        let start = Instant::now();
        loop {
            let oper = fs::read_to_string(sys.join("operstate")).unwrap_or_default();
            let port = fs::read_to_string(sys.join("brport/state")).unwrap_or_default();
            // Bridge port state 3 is BR_STATE_FORWARDING.
            if oper.trim() == "up" && port.trim() == "3" {
                return Ok(());
            }
            if start.elapsed() > LINK_WAIT {
                return Err(format!(
                    "netns lab: {veth} not forwarding after {LINK_WAIT:?} \
                     (operstate {:?}, bridge port state {:?})",
                    oper.trim(),
                    port.trim()
                ));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The start of every name this lab gives a namespace, bridge or veth.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// How many hosts the lab has.
    pub fn hosts(&self) -> usize {
        self.hosts
    }

    /// Host `k`'s network namespace (for `ip -n NS ...` or `ip netns exec NS ...`).
    pub fn namespace(&self, k: usize) -> &str {
        &self.namespaces[self.check(k)]
    }

    /// Host `k`'s veth end in the root namespace (a port of the bridge).
    pub fn veth(&self, k: usize) -> &str {
        &self.veths[self.check(k)]
    }

    /// The bridge's (the coordinator's) address, e.g. `10.23.4.1`.
    pub fn coordinator_ip(&self) -> String {
        self.address(1)
    }

    /// Host `k`'s address on its `eth0`: `.(k+2)` of the lab's /24.
    pub fn host_ip(&self, k: usize) -> String {
        self.address(self.check(k) + 2)
    }

    fn address(&self, last: usize) -> String {
        let [a, b, c] = self.net.unwrap_or([0; 3]);
        format!("{a}.{b}.{c}.{last}")
    }

    /// A command that runs `program args...` on host `k`: in its network namespace and
    /// in a private mount namespace with a fresh tmpfs on `/dev/shm` and on
    /// `/tmp/iceoryx2`. Arguments added to the command afterwards go to `program`;
    /// its environment, working folder and stdio are the command's as usual.
    ///
    /// The chain `ip netns exec` → `unshare` → `sh` → `program` replaces itself at
    /// each step (`exec`), so [`std::process::Child::id`] is the program's own pid: a
    /// signal sent to it (SIGINT, SIGTERM, `Child::kill`'s SIGKILL) reaches the program
    /// alone, and the exit status is the program's. If the namespace setup fails, the
    /// program does not run and the command exits with 125 and a `netns lab:` line on
    /// stderr. The pid is in the host's namespace (in [`Lab::pids`]) a little before
    /// the program runs: a signal sent in that moment kills the setup instead, the
    /// program never starts and no listing is written, so wait for a sign of life from
    /// the program (a line of output, a file it writes) before signalling it.
    ///
    /// Next to the program runs a small watcher (in its own session, ignoring SIGHUP,
    /// SIGINT, SIGQUIT and SIGTERM) that writes the listing [`Lab::leftovers`] returns
    /// once the program, and every process that inherited its fd 9 (the write end of a
    /// FIFO, not close-on-exec), have exited, whatever killed them. [`Lab::pids`] lists
    /// the watcher too. Only SIGKILL stops the watcher, and then no listing is written.
    pub fn command(&self, k: usize, program: &Path, args: &[&str]) -> Command {
        let k = self.check(k);
        let seq = self.commands.fetch_add(1, Ordering::Relaxed);
        let dir = self.dir.as_deref().unwrap_or(Path::new("/nonexistent"));
        let stem = dir.join(format!("h{k}-{seq}"));
        let mut cmd = Command::new(&self.ip);
        cmd.args(["netns", "exec", &self.namespaces[k]])
            .args(["unshare", "--mount", "--propagation", "private", "--"])
            .args(["sh", "-c", MAIN, "sh", WATCH])
            .arg(&stem)
            .arg(self.listing(k))
            .arg(program)
            .args(args);
        cmd
    }

    /// Where host `k`'s listing goes.
    fn listing(&self, k: usize) -> PathBuf {
        let dir = self.dir.as_deref().unwrap_or(Path::new("/nonexistent"));
        dir.join(format!("h{k}.left"))
    }

    /// What a program on host `k` left in its private `/dev/shm` and `/tmp/iceoryx2`
    /// when it exited: the full path of every entry that is not a directory (iceoryx2
    /// keeps its `services/` and `nodes/` folders), sorted; so `Some(vec![])` is a
    /// clean exit. With several commands run on host `k`, this is the listing of the
    /// one that finished last.
    ///
    /// The listing is written a moment after the program exits, so this first waits
    /// (up to 10 s) for the listing of every command on host `k` whose program has
    /// exited; commands still running are not waited for. `None` when no listing was
    /// written: nothing ran to the end on host `k`, or its watcher was killed, or a
    /// process that inherited the program's fd 9 is still running.
    pub fn leftovers(&self, k: usize) -> Option<Vec<String>> {
        let k = self.check(k);
        let dir = self.dir.as_deref()?;
        let start = Instant::now();
        while start.elapsed() < LISTING_WAIT && self.listing_pending(dir, k) {
            std::thread::sleep(Duration::from_millis(10));
        }
        let text = fs::read_to_string(self.listing(k)).ok()?;
        let mut found: Vec<String> = text.lines().map(String::from).collect();
        found.sort();
        Some(found)
    }

    /// Whether a command on host `k` has a program that exited and a watcher that is
    /// alive and has not written its listing yet.
    fn listing_pending(&self, dir: &Path, k: usize) -> bool {
        let read_pid =
            |path: PathBuf| -> Option<u32> { fs::read_to_string(path).ok()?.trim().parse().ok() };
        let Ok(entries) = fs::read_dir(dir) else {
            return false;
        };
        let head = format!("h{k}-");
        entries.flatten().any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(stem) = name.strip_suffix(".pid").filter(|s| s.starts_with(&head)) else {
                return false;
            };
            let program = read_pid(dir.join(format!("{stem}.pid")));
            let watcher = read_pid(dir.join(format!("{stem}.watcher")));
            let done = dir.join(format!("{stem}.done")).exists();
            !done
                && program.is_some_and(|p| !crate::pid_alive(p))
                && watcher.is_some_and(crate::pid_alive)
        })
    }

    /// Pids of every process in host `k`'s network namespace (`ip netns pids`): the
    /// programs, their children and the listing watchers. Empty if `ip` fails.
    pub fn pids(&self, k: usize) -> Vec<u32> {
        let ns = self.namespace(k);
        self.ip_output(&["netns", "pids", ns])
            .map(|out| {
                out.split_whitespace()
                    .filter_map(|p| p.parse().ok())
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Cuts (`up == false`) or mends host `k`'s cable: sets its veth end in the root
    /// namespace down or up. While it is down the host's `eth0` has no carrier and
    /// packets either way are dropped silently (connections time out; nothing is
    /// refused).
    ///
    /// Mending returns once the bridge port forwards again, and first forgets the
    /// neighbour (ARP) entries between the host and the coordinator on both sides:
    /// address resolutions that started while the cable was cut would otherwise fail
    /// a moment later and hand the first connections after the mend an
    /// `EHOSTUNREACH` ("No route to host"), as a real re-plugged cable may.
    pub fn set_link(&self, k: usize, up: bool) -> Result<(), String> {
        let veth = self.veth(k);
        if !up {
            return self.ip(&["link", "set", veth, "down"]);
        }
        self.ip(&["link", "set", veth, "up"])?;
        self.wait_forwarding(k)?;
        let bridge = self.bridge.as_deref().unwrap_or_default();
        self.ip(&["neigh", "flush", "dev", bridge, "to", &self.host_ip(k)])?;
        self.ip(&["-n", self.namespace(k), "neigh", "flush", "dev", "eth0"])
    }

    /// Host index `k`, checked.
    fn check(&self, k: usize) -> usize {
        assert!(
            k < self.hosts,
            "netns lab {}: host {k} asked, it has {} hosts",
            self.prefix,
            self.hosts
        );
        k
    }

    /// Runs `ip ARGS...`, which must succeed.
    fn ip(&self, args: &[&str]) -> Result<(), String> {
        self.ip_output(args).map(drop)
    }

    /// Runs `ip ARGS...`, which must succeed, and returns its stdout.
    fn ip_output(&self, args: &[&str]) -> Result<String, String> {
        let shown = || format!("{} {}", self.ip.display(), args.join(" "));
        let out = Command::new(&self.ip)
            .args(args)
            .output()
            .map_err(|e| format!("netns lab: `{}`: {e}", shown()))?;
        if !out.status.success() {
            return Err(format!(
                "netns lab: `{}` failed ({}): {}",
                shown(),
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        // Kill what is left on the hosts, so that the namespaces die with their names.
        let start = Instant::now();
        loop {
            let pids: Vec<String> = (0..self.namespaces.len())
                .flat_map(|k| self.pids(k))
                .map(|p| p.to_string())
                .collect();
            if pids.is_empty() || start.elapsed() > Duration::from_secs(5) {
                break;
            }
            // The shell's own `kill`, since procps may be absent.
            let _ = Command::new("sh")
                .args(["-c", "kill -9 \"$@\" 2>/dev/null", "sh"])
                .args(&pids)
                .status();
            std::thread::sleep(Duration::from_millis(20));
        }
        for veth in std::mem::take(&mut self.veths) {
            let _ = self.ip(&["link", "del", &veth]);
        }
        if let Some(bridge) = self.bridge.take() {
            let _ = self.ip(&["link", "del", &bridge]);
        }
        for ns in std::mem::take(&mut self.namespaces) {
            let _ = self.ip(&["netns", "del", &ns]);
        }
        if let Some(dir) = self.dir.take() {
            let _ = fs::remove_dir_all(dir);
        }
    }
}

/// `tag` (its first four ASCII letters or digits, lowercased, or `lab`), then the pid
/// in 5 base-36 digits and the counter in 2: at most 11 bytes, leaving 4 for suffixes.
fn prefix(tag: &str, pid: u32, n: usize) -> String {
    let mut tag: String = tag
        .chars()
        .filter(char::is_ascii_alphanumeric)
        .map(|c| c.to_ascii_lowercase())
        .take(4)
        .collect();
    if tag.is_empty() {
        tag.push_str("lab");
    }
    // 36^5 exceeds the largest pid Linux allows (2^22); the counter wraps at 36^2.
    format!("{tag}{}{}", base36(pid as usize, 5), base36(n % 1296, 2))
}

/// `n` in base 36, lowercase, zero-padded to `width` digits.
fn base36(mut n: usize, width: usize) -> String {
    let mut digits = Vec::new();
    while n > 0 || digits.len() < width {
        digits.push(b"0123456789abcdefghijklmnopqrstuvwxyz"[n % 36]);
        n /= 36;
    }
    digits.reverse();
    String::from_utf8(digits).unwrap_or_default()
}

/// A well-spread 64-bit mix of `a` and `b` (splitmix64's finaliser).
fn mix(a: u64, b: u64) -> u64 {
    let mut z = a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.wrapping_add(0x632b_e59b_d9b4_e019);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Whether two IPv4 prefixes `(address, length)` share an address. A length-0 prefix
/// (a default route written as `0.0.0.0/0`) overlaps nothing here: routes through a
/// gateway do not claim addresses.
fn overlaps((a, la): (u32, u8), (b, lb): (u32, u8)) -> bool {
    let len = la.min(lb);
    if len == 0 {
        return false;
    }
    let mask = u32::MAX << (32 - u32::from(len));
    a & mask == b & mask
}

/// The effective uid, from `/proc/self/status`.
fn effective_uid() -> Result<u32, String> {
    let status = fs::read_to_string("/proc/self/status")
        .map_err(|e| format!("netns lab: /proc/self/status: {e}"))?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("Uid:"))
        .and_then(|ids| ids.split_whitespace().nth(1))
        .and_then(|id| id.parse().ok())
        .ok_or_else(|| "netns lab: no effective uid in /proc/self/status".to_string())
}

/// `ip` on the `PATH` or in the sbin folders a non-root `PATH` may lack.
fn find_ip() -> Result<PathBuf, String> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/sbin", "/usr/bin", "/bin"].map(PathBuf::from))
        .map(|d| d.join("ip"))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            "netns lab: `ip` not found on the PATH nor in /usr/sbin or /sbin \
             (install iproute2)"
                .to_string()
        })
}

/// Whether `tool --version` runs.
fn check_tool(tool: &str, package: &str) -> Result<(), String> {
    match Command::new(tool).arg("--version").output() {
        Ok(out) if out.status.success() => Ok(()),
        Ok(out) => Err(format!(
            "netns lab: `{tool} --version` failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )),
        Err(e) if e.kind() == ErrorKind::NotFound => Err(format!(
            "netns lab: `{tool}` not found on the PATH (install {package})"
        )),
        Err(e) => Err(format!("netns lab: `{tool} --version`: {e}")),
    }
}
