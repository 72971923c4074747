//! Guards a process of a run against what shared memory and the transport can do to
//! it: a damaged segment, a wait inside the transport that never ends, a coordinator
//! that is gone. One module, installed by every process of a run ([`install`]), so no
//! process of a run hangs or outlives it, whatever broke.
//!
//! Contract:
//! - **Damaged segments.** A shared-memory file truncated under a live mapping makes a
//!   read beyond its end raise SIGBUS (`BUS_ADRERR`). The handler maps a page of zeros
//!   over the faulting page and lets the read go on: what the process then reads there
//!   is zeros, which fails the run's MAC and is dropped as `unauthenticated`, so the
//!   sender of that segment falls silent and the coordinator's health timeout declares
//!   it hung. Each page so replaced is counted ([`damaged_pages`]) and said on stderr.
//!   Any other SIGSEGV or SIGBUS (garbage pointers in a segment overwritten, or a bug)
//!   is said on stderr with its address; the children this process registered are
//!   killed, and the process then dies of the signal as it would have.
//! - **Stuck processes.** A [`Watchdog`] thread ends the process (after killing its
//!   registered children) when SIGINT or SIGTERM came and the process has not ended
//!   within the grace; when its main loop has not called [`pet`] for the stuck limit;
//!   or when the coordinator it serves is gone and it has not ended within the grace.
//!   iceoryx2's own handler still sees the signals: ours chains to it.
//! - Everything a signal handler touches is a static atomic; it writes with `write(2)`
//!   and allocates nothing.

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Child processes to kill when this process must end abruptly (0: free slot).
static CHILDREN: [AtomicU32; 2048] = [const { AtomicU32::new(0) }; 2048];
static TERMINATION: AtomicBool = AtomicBool::new(false);
static PREVIOUS: [AtomicUsize; 2] = [AtomicUsize::new(0), AtomicUsize::new(0)];
static PREVIOUS_FLAGS: [AtomicUsize; 2] = [AtomicUsize::new(0), AtomicUsize::new(0)];
static DAMAGED: AtomicU64 = AtomicU64::new(0);
static PAGE: AtomicUsize = AtomicUsize::new(4096);
/// Milliseconds since [`EPOCH`] at the last [`pet`].
static LAST_PET: AtomicU64 = AtomicU64::new(0);
static INSTALLED: AtomicBool = AtomicBool::new(false);
/// SIGCHLDs received, plus one once the handler is in (0: no handler, nothing known).
static CHILD_EXITS: AtomicU64 = AtomicU64::new(0);
static WATCHING_CHILDREN: AtomicBool = AtomicBool::new(false);
static PREVIOUS_CHLD: AtomicUsize = AtomicUsize::new(0);
static PREVIOUS_CHLD_FLAGS: AtomicUsize = AtomicUsize::new(0);
/// The process's name in messages (a leaked string, set once before the handlers).
static WHO: std::sync::OnceLock<&'static str> = std::sync::OnceLock::new();
static EPOCH: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();

/// Pages of zeros mapped at most over damaged segments before the process gives up.
const MAX_DAMAGED_PAGES: u64 = 65_536;

/// How the process ends when the watchdog ends it.
pub const EXIT_STUCK: i32 = 70;

fn now_ms() -> u64 {
    EPOCH.get_or_init(Instant::now).elapsed().as_millis() as u64
}

/// Says the main loop is alive.
pub fn pet() {
    LAST_PET.store(now_ms(), Ordering::Relaxed);
}

/// Pages of shared memory found beyond the end of their file and replaced by zeros.
pub fn damaged_pages() -> u64 {
    DAMAGED.load(Ordering::Relaxed)
}

/// Whether SIGINT or SIGTERM reached this process since [`install`].
pub fn termination_requested() -> bool {
    TERMINATION.load(Ordering::Relaxed)
}

/// Whether [`install`] ran in this process (its handlers then see SIGINT and SIGTERM).
pub fn installed() -> bool {
    INSTALLED.load(Ordering::Acquire)
}

/// Kills `pid` too if this process must end abruptly.
pub fn register_child(pid: u32) {
    for slot in &CHILDREN {
        if slot
            .compare_exchange(0, pid, Ordering::AcqRel, Ordering::Relaxed)
            .is_ok()
        {
            return;
        }
    }
}

/// `pid` is gone (reaped): no longer killed.
pub fn unregister_child(pid: u32) {
    for slot in &CHILDREN {
        let _ = slot.compare_exchange(pid, 0, Ordering::AcqRel, Ordering::Relaxed);
    }
}

fn kill_children() {
    for slot in &CHILDREN {
        let pid = slot.load(Ordering::Relaxed);
        if pid > 1 {
            // Safety: kill(2) is async-signal-safe.
            unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
        }
    }
}

/// Writes `parts` to stderr without allocating (usable in a signal handler).
fn say(parts: &[&[u8]]) {
    for p in parts {
        // Safety: write(2) is async-signal-safe; a failed write is ignored.
        unsafe { libc::write(2, p.as_ptr().cast(), p.len()) };
    }
}

/// `v` in hexadecimal into `buf`, without allocating.
fn hex(v: usize, buf: &mut [u8; 18]) -> &[u8] {
    buf[0] = b'0';
    buf[1] = b'x';
    for i in 0..16 {
        let d = ((v >> ((15 - i) * 4)) & 0xf) as u8;
        buf[2 + i] = if d < 10 { b'0' + d } else { b'a' + d - 10 };
    }
    &buf[..]
}

fn who() -> &'static [u8] {
    WHO.get().map_or(&b"process"[..], |w| w.as_bytes())
}

extern "C" fn on_fault(sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    // Safety: the kernel hands a valid siginfo to an SA_SIGINFO handler.
    let (addr, code) = unsafe { ((*info).si_addr() as usize, (*info).si_code) };
    let mut buf = [0u8; 18];
    if sig == libc::SIGBUS
        && code == libc::BUS_ADRERR
        && addr != 0
        && DAMAGED.load(Ordering::Relaxed) < MAX_DAMAGED_PAGES
    {
        let page = PAGE.load(Ordering::Relaxed);
        let start = addr & !(page - 1);
        // Safety: the page lies in a mapping of a file that was truncated under it
        // (BUS_ADRERR); replacing it by anonymous zeros touches nothing else.
        let p = unsafe {
            libc::mmap(
                start as *mut libc::c_void,
                page,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS | libc::MAP_FIXED,
                -1,
                0,
            )
        };
        if p != libc::MAP_FAILED {
            let n = DAMAGED.fetch_add(1, Ordering::Relaxed) + 1;
            // The first pages, then every power of two: a segment of many pages must
            // not flood (and, on a full pipe, block) stderr.
            if n > 4 && !n.is_power_of_two() {
                return;
            }
            say(&[
                who(),
                b": shared memory damaged (a segment truncated; SIGBUS at ",
                hex(addr, &mut buf),
                b"): reading zeros there, which no MAC accepts\n",
            ]);
            return;
        }
    }
    let name: &[u8] = if sig == libc::SIGBUS {
        b"SIGBUS"
    } else {
        b"SIGSEGV"
    };
    say(&[
        who(),
        b": fatal ",
        name,
        b" at ",
        hex(addr, &mut buf),
        b" (the run's shared memory is damaged, or this is a bug); its agent processes are killed\n",
    ]);
    kill_children();
    // Die of the signal as without this handler: the default action, on return.
    // Safety: resetting a signal's disposition is async-signal-safe.
    unsafe { libc::signal(sig, libc::SIG_DFL) };
}

extern "C" fn on_termination(sig: libc::c_int, info: *mut libc::siginfo_t, ctx: *mut libc::c_void) {
    TERMINATION.store(true, Ordering::Relaxed);
    let k = usize::from(sig == libc::SIGTERM);
    chain(&PREVIOUS[k], &PREVIOUS_FLAGS[k], sig, info, ctx);
}

/// Calls the handler that was installed before ours (in `prev`, with its `flags`), as
/// it was installed; nothing for the default action or "ignore".
fn chain(
    prev: &AtomicUsize,
    flags: &AtomicUsize,
    sig: libc::c_int,
    info: *mut libc::siginfo_t,
    ctx: *mut libc::c_void,
) {
    let prev = prev.load(Ordering::Relaxed);
    if prev == libc::SIG_DFL || prev == libc::SIG_IGN {
        return;
    }
    // Safety: `prev` is the handler installed before ours, called as it was installed.
    unsafe {
        if flags.load(Ordering::Relaxed) & libc::SA_SIGINFO as usize != 0 {
            let f: extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) =
                std::mem::transmute(prev);
            f(sig, info, ctx);
        } else {
            let f: extern "C" fn(libc::c_int) = std::mem::transmute(prev);
            f(sig);
        }
    }
}

/// Installs `handler` for `sig` (with `SA_SIGINFO | SA_ONSTACK` and `flags`); the
/// action it replaced, or `None` if the kernel refused.
fn set_handler(
    sig: libc::c_int,
    handler: extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void),
    flags: libc::c_int,
) -> Option<libc::sigaction> {
    // Safety: a zeroed sigaction is valid; the handler has the SA_SIGINFO signature.
    unsafe {
        let mut new: libc::sigaction = std::mem::zeroed();
        new.sa_sigaction = handler as usize;
        new.sa_flags = libc::SA_SIGINFO | libc::SA_ONSTACK | flags;
        libc::sigemptyset(&mut new.sa_mask);
        let mut old: libc::sigaction = std::mem::zeroed();
        (libc::sigaction(sig, &new, &mut old) == 0).then_some(old)
    }
}

/// Installs the handlers in this process, named `who` in messages. Call it after the
/// transport's node exists (iceoryx2 installs its termination handler then; ours
/// chains to it). Once per process; later calls do nothing.
pub fn install(who: &str) {
    if INSTALLED.swap(true, Ordering::AcqRel) {
        return;
    }
    let _ = WHO.set(Box::leak(who.to_string().into_boxed_str()));
    pet();
    // Safety: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    if page > 0 {
        PAGE.store(page as usize, Ordering::Relaxed);
    }
    for (k, sig) in [libc::SIGINT, libc::SIGTERM].into_iter().enumerate() {
        if let Some(old) = set_handler(sig, on_termination, 0) {
            PREVIOUS[k].store(old.sa_sigaction, Ordering::Relaxed);
            PREVIOUS_FLAGS[k].store(old.sa_flags as usize, Ordering::Relaxed);
        }
    }
    set_handler(libc::SIGBUS, on_fault, 0);
    set_handler(libc::SIGSEGV, on_fault, 0);
}

extern "C" fn on_child(sig: libc::c_int, info: *mut libc::siginfo_t, ctx: *mut libc::c_void) {
    CHILD_EXITS.fetch_add(1, Ordering::SeqCst);
    chain(&PREVIOUS_CHLD, &PREVIOUS_CHLD_FLAGS, sig, info, ctx);
}

/// Counts this process's children's exits from here on ([`child_exits`]), so that a
/// parent asks the kernel whether a child has exited only after one has: the
/// coordinator checked every live agent at every step and every wake of its
/// collection, one `wait4` each (in a 4-agent run 1.5% of every sample, `perf`, on
/// the step's critical path; at 256 agents 256 calls a step and more). A SIGCHLD
/// handler installed before is still called. Once per process; later calls do
/// nothing (a second install would chain to our own handler, which would then call
/// itself).
pub fn watch_children() {
    if WATCHING_CHILDREN.swap(true, Ordering::AcqRel) {
        return;
    }
    // SA_RESTART so that no other system call of the process fails with EINTR for a
    // child's exit, SA_NOCLDSTOP as stops are no exits.
    let flags = libc::SA_RESTART | libc::SA_NOCLDSTOP;
    let Some(old) = set_handler(libc::SIGCHLD, on_child, flags) else {
        return;
    };
    PREVIOUS_CHLD.store(old.sa_sigaction, Ordering::Relaxed);
    PREVIOUS_CHLD_FLAGS.store(old.sa_flags as usize, Ordering::Relaxed);
    CHILD_EXITS.fetch_add(1, Ordering::SeqCst);
}

/// A count that changes whenever a child of this process exits, once
/// [`watch_children`] is in (`None` before: then nothing is known, ask the kernel).
/// Read it *before* asking whether a child has exited: if the answer is "running",
/// the child cannot have exited unseen while the count is still the one read.
pub fn child_exits() -> Option<u64> {
    Some(CHILD_EXITS.load(Ordering::SeqCst)).filter(|&n| n != 0)
}

/// What makes the watchdog end the process.
pub struct Watchdog {
    /// How long after SIGINT/SIGTERM (or after the coordinator is gone) the process
    /// may take to end by itself.
    pub grace: Duration,
    /// End the process when its main loop has not called [`pet`] for this long.
    pub stuck: Option<Duration>,
    /// Whether the coordinator this process serves is gone.
    pub orphaned: Option<Box<dyn Fn() -> bool + Send>>,
    /// How often it looks (every look wakes its thread). A limit is acted on up to
    /// two looks after it passes: one to see the cause, one past the limit counted
    /// from there.
    pub every: Duration,
}

impl Watchdog {
    /// Starts the watchdog thread; it lives as long as the process.
    pub fn start(self) {
        pet();
        let spawned = std::thread::Builder::new()
            .name("watchdog".into())
            .spawn(move || self.watch());
        if let Err(e) = spawned {
            eprintln!(
                "{}: no watchdog thread: {e}",
                String::from_utf8_lossy(who())
            );
        }
    }

    fn watch(self) {
        let mut asked: Option<Instant> = None;
        let mut orphaned_since: Option<Instant> = None;
        let mut last = Instant::now();
        loop {
            std::thread::sleep(self.every);
            if last.elapsed() >= Duration::from_secs(2) {
                // The whole process was stopped (SIGSTOP, a suspended machine), not
                // stuck: count from now.
                pet();
                orphaned_since = None;
            }
            last = Instant::now();
            if termination_requested() {
                let t = *asked.get_or_insert_with(Instant::now);
                if t.elapsed() >= self.grace {
                    end(&format!(
                        "did not end within {:?} of SIGINT/SIGTERM (stuck in the transport?)",
                        self.grace
                    ));
                }
            }
            if let Some(limit) = self.stuck {
                let idle = now_ms().saturating_sub(LAST_PET.load(Ordering::Relaxed));
                if idle >= limit.as_millis() as u64 {
                    end(&format!(
                        "made no progress for {:?} (stuck in the transport?)",
                        Duration::from_millis(idle)
                    ));
                }
            }
            if let Some(gone) = &self.orphaned {
                if gone() {
                    let t = *orphaned_since.get_or_insert_with(Instant::now);
                    if t.elapsed() >= self.grace {
                        end(&format!(
                            "its coordinator is gone and it did not end within {:?}",
                            self.grace
                        ));
                    }
                } else {
                    orphaned_since = None;
                }
            }
        }
    }
}

/// Ends the process now, after killing its registered children, saying why if stderr
/// takes it (never waiting for a full pipe: the process may be stuck on one).
fn end(why: &str) -> ! {
    kill_children();
    // Safety: fcntl on the process's own stderr descriptor.
    unsafe {
        let flags = libc::fcntl(2, libc::F_GETFL);
        if flags >= 0 {
            libc::fcntl(2, libc::F_SETFL, flags | libc::O_NONBLOCK);
        }
    }
    let line = format!("{}: {why}; ending it now\n", String::from_utf8_lossy(who()));
    say(&[line.as_bytes()]);
    // Safety: _exit ends the process at once, without running destructors that could
    // block on the very state the process is stuck in.
    unsafe { libc::_exit(EXIT_STUCK) }
}

/// What a caught panic said.
pub fn panic_text(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic".to_string())
}

/// Runs `f` on a thread and waits for it at most `limit`; `None` if it did not finish
/// by then (the thread is left to finish or to die with the process).
pub fn within<T: Send + 'static>(
    limit: Duration,
    f: impl FnOnce() -> T + Send + 'static,
) -> Option<T> {
    let (tx, rx) = std::sync::mpsc::channel();
    let spawned = std::thread::Builder::new()
        .name("bounded".into())
        .spawn(move || {
            let _ = tx.send(f());
        });
    if spawned.is_err() {
        return None;
    }
    let end = Instant::now() + limit;
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(v) => return Some(v),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return None,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                pet();
                if Instant::now() >= end {
                    return None;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child's exit changes the count, so a parent that reads it before asking the
    /// kernel never takes an exited child for a running one.
    #[test]
    fn a_child_exit_changes_the_count_of_child_exits() {
        watch_children();
        let before = child_exits().expect("the handler is in");
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let start = Instant::now();
        while child_exits() == Some(before) && start.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_ne!(child_exits(), Some(before), "no SIGCHLD counted");
        assert!(child.try_wait().unwrap().is_some());
        watch_children();
        assert!(child_exits().is_some(), "a second call changes nothing");
    }

    #[test]
    fn hex_is_zero_padded() {
        let mut b = [0u8; 18];
        assert_eq!(hex(0xdead_beef, &mut b), b"0x00000000deadbeef");
    }

    #[test]
    fn a_bounded_call_returns_or_is_given_up() {
        assert_eq!(within(Duration::from_secs(5), || 7), Some(7));
        let t = Instant::now();
        assert_eq!(
            within(Duration::from_millis(200), || std::thread::sleep(
                Duration::from_secs(30)
            )),
            None
        );
        assert!(t.elapsed() < Duration::from_secs(5));
    }

    #[test]
    fn a_truncated_mapping_reads_zeros_and_is_counted() {
        install("guard-test");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("segment");
        let page = PAGE.load(Ordering::Relaxed);
        std::fs::write(&path, vec![7u8; 2 * page]).unwrap();
        let f = std::fs::File::open(&path).unwrap();
        use std::os::fd::AsRawFd;
        // Safety: a shared read mapping of a file this test owns.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                2 * page,
                libc::PROT_READ,
                libc::MAP_SHARED,
                f.as_raw_fd(),
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED);
        let bytes = p as *const u8;
        // Safety: within the mapping.
        assert_eq!(unsafe { bytes.add(page).read_volatile() }, 7);
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(0)
            .unwrap();
        let before = damaged_pages();
        // Safety: within the mapping; the page beyond the file's end faults and is
        // replaced by zeros.
        assert_eq!(unsafe { bytes.add(page + 8).read_volatile() }, 0);
        assert_eq!(damaged_pages(), before + 1);
    }
}
