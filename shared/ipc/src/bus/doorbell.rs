//! Doorbells: a waiting agent is woken once, when the last message it waits for has
//! landed, not once per message.
//!
//! Every agent has a slot of counters in one shared-memory file of the run, and so
//! has the world (the coordinator, waiting for the step's commands: the slot after the
//! agents', [`Doorbells::world`]; the last, [`Doorbells::ticks`], is the ticks')
//! (`/dev/shm/<prefix>doorbells`, created by the coordinator, removed with the run's
//! other objects): `arrivals`, counted up by every sender after each message it puts
//! into the agent's inbox, and `target`, the count at which the agent asks to be
//! woken. A sender wakes the agent only when its own count hits the target exactly
//! ([`Doorbells::ring`]), so each wait costs one wake-up however many peers the agent
//! hears.
//!
//! How it is woken: an agent waiting for its peers sleeps on the doorbell itself, a
//! futex on its `arrivals` count ([`Doorbells::sleep_until`], [`Doorbells::wake`]),
//! so a sender needs no port to wake it. (A notifier per pair of linked agents, with
//! the event service it opens, cost about a third of a millisecond each to open, a
//! third of the cost of a new link: at 256 agents, seconds of the first step.)
//! Whoever waits on several inboxes at once (a relay standing in for agents on another
//! host) waits on their events instead, and marks their slots so
//! ([`Doorbells::wait_by_event`]): senders then notify the event as well. The world
//! wakes an agent there too when it has word for it (a peer gone, the run stopped):
//! that is no counted message, so it counts once and wakes ([`Doorbells::nudge`]),
//! and a sleep about to start on the count read before returns at once. The
//! coordinator waits for the step's commands on the world's slot, woken at its target
//! by the last agent's command. Agents waiting for their ticks share one more slot,
//! [`Doorbells::ticks`]: the world nudges it once a step's ticks are all out, waking
//! them with one call ([`Doorbells::sleep_while`]).
//!
//! Contract (why no wake-up is lost, all operations sequentially consistent): the
//! recipient reads `arrivals` as `seen` *before* draining its inbox; any message it
//! still misses after the drain was counted after that read. It then stores
//! `target = seen + missing` and reads `arrivals` again, sleeping only if it is still
//! below the target ([`Doorbells::wake_at`]). A sender that brings the count to the
//! target either counted before that second read (the recipient does not sleep) or
//! after the store (it sees the target and notifies). Counts from messages the
//! recipient does not wait for (a later phase) only make it wake early; a wake is
//! never late. On the futex the second read is the value the sleep waits on: a sender
//! counting between the read and the sleep changes it, and the sleep returns at once.
//! A recipient whose drained messages are used up, with the count unmoved since the
//! read before that drain (same wait), sleeps without draining again: nothing was
//! counted since. After a sleep it drains whatever the count says. The wait for a
//! step's states may take `seen` from before the step's tick (the agent's count as it
//! sent its command): no state of the step can be counted before it, so it sleeps at
//! once, and drains once when all are in.
//! Every sleep still ends after a slice, so a damaged counter costs time, never a
//! hang.
//!
//! How long a wait polls before it sleeps ([`Backoff`], the spin-yield-park idle
//! strategy of low-latency middleware such as Aeron's): waking a sleeping process costs
//! the waker a system call and, when the woken process's core has gone idle, the
//! woken one tens of microseconds before it runs (on this project's 2-core virtual
//! machine a futex round trip between two processes took 60 us across cores, 6 us on
//! one). A wait that is usually that short (a few agents, whose whole step is about
//! 100 us) first polls its count for at most [`SPIN_BUDGET`], giving its core to any
//! process that can run there between polls (`sched_yield`), and sleeps only if the
//! count has not moved by then; a sender wakes only sleepers (each slot counts its
//! [`Slot::sleepers`]), so a wait that ends while polling costs no system call on
//! either side. Every other wait (waits of dozens or hundreds of agents, hundreds of
//! microseconds and more) sleeps at once, except that an agent's wait for its peers
//! first gives its core away once ([`yield_once`]) and sleeps only if the count is
//! still short then: a waiter polls only while its recent waits ([`Backoff`]) were
//! shorter than [`SPIN_WORTH`]. The sleeper count keeps the
//! contract: a sleeper counts itself before it reads the count it sleeps on, and a
//! sender reads the sleepers after it counts, so either the sleeper sees the new count
//! (and does not sleep) or the sender sees the sleeper (and wakes it).

use super::BusError;
use std::sync::atomic::{AtomicU64, Ordering::SeqCst};

/// One agent's counters, a cache line each so that agents do not contend.
#[repr(C, align(64))]
struct Slot {
    /// Also the futex word an agent sleeps on (its low 32 bits).
    arrivals: AtomicU64,
    target: AtomicU64,
    /// Non-zero: whoever waits on this slot sleeps on its event (an agent's inbox
    /// event, the world's command event), not on the doorbell: a relay, which waits on
    /// many channels at once.
    by_event: AtomicU64,
    /// How many sleep on this slot's futex right now: a sender makes the wake-up
    /// system call only when someone does. A sleeper killed in its sleep leaves its
    /// count behind: senders then make the call for nobody, as they all did before the
    /// count, which costs a system call and loses no wake-up.
    sleepers: AtomicU64,
}

const SLOT: usize = std::mem::size_of::<Slot>();

/// The run's doorbells, mapped into this process.
pub struct Doorbells {
    slots: *const Slot,
    agents: usize,
    bytes: usize,
}

// The mapping is shared memory used only through atomics.
unsafe impl Send for Doorbells {}

/// Slots of a run of `agents` agents: theirs, the world's and the ticks'.
fn slots(agents: usize) -> usize {
    agents + 2
}

/// The shared-memory object's name for a run's `prefix`.
pub fn object_name(prefix: &str) -> String {
    format!("/{prefix}doorbells")
}

impl Doorbells {
    /// Creates the run's doorbells for `agents` agents (the coordinator), zeroed: a
    /// file left by an earlier run of the same name is taken over and cleared (a stale
    /// mark of a slot waited on by event would cost notifications for good).
    pub fn create(prefix: &str, agents: usize) -> Result<Self, BusError> {
        let flags = libc::O_RDWR | libc::O_CREAT;
        let fd = shm_open(prefix, flags)?;
        let bytes = slots(agents) * SLOT;
        // Safety: `fd` is a file descriptor this function owns.
        let sized = unsafe { libc::ftruncate(fd, bytes as libc::off_t) };
        if sized != 0 {
            let e = std::io::Error::last_os_error();
            unsafe { libc::close(fd) };
            return Err(os_error("size the doorbells", e));
        }
        let bells = Self::map(fd, agents, bytes)?;
        for i in 0..slots(agents) {
            let s = bells.slot(i).expect("a slot of the mapping");
            for word in [&s.arrivals, &s.target, &s.by_event, &s.sleepers] {
                word.store(0, SeqCst);
            }
        }
        Ok(bells)
    }

    /// Opens the run's doorbells (an agent, a relay), checking they hold the slots of
    /// `agents` agents, the world's and the ticks'.
    pub fn open(prefix: &str, agents: usize) -> Result<Self, BusError> {
        let fd = shm_open(prefix, libc::O_RDWR)?;
        let bytes = slots(agents) * SLOT;
        // Safety: `st` is written by fstat for a descriptor this function owns.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        if unsafe { libc::fstat(fd, &mut st) } != 0 || (st.st_size as usize) < bytes {
            unsafe { libc::close(fd) };
            return Err(BusError::Transport {
                what: format!(
                    "doorbells of the run: fewer than the slots of {agents} agents, the world and the ticks"
                ),
                source: "the shared-memory file is too small".into(),
            });
        }
        Self::map(fd, agents, bytes)
    }

    fn map(fd: libc::c_int, agents: usize, bytes: usize) -> Result<Self, BusError> {
        // Safety: a fresh shared mapping of `bytes` of the file; the descriptor is not
        // needed once mapped.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                bytes,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                0,
            )
        };
        let e = std::io::Error::last_os_error();
        unsafe { libc::close(fd) };
        if ptr == libc::MAP_FAILED {
            return Err(os_error("map the doorbells", e));
        }
        Ok(Doorbells {
            slots: ptr.cast(),
            agents,
            bytes,
        })
    }

    fn slot(&self, agent: usize) -> Option<&Slot> {
        // Safety: the mapping holds `slots(agents)` slots, page-aligned, for as long as
        // self.
        (agent < slots(self.agents)).then(|| unsafe { &*self.slots.add(agent) })
    }

    /// The world's slot: agents count their commands into it, and the coordinator asks
    /// to be woken when the last command it awaits lands.
    pub fn world(&self) -> usize {
        self.agents
    }

    /// The ticks' slot, one for every agent: agents waiting for their tick sleep on
    /// it, and the world, once a step's ticks are all out, counts once and wakes them
    /// all with one call ([`Doorbells::nudge`]). A peer's message, counted on the
    /// recipient's own slot, does not wake an agent that waits for its tick.
    pub fn ticks(&self) -> usize {
        self.agents + 1
    }

    /// A sender, after putting a message into `agent`'s inbox: counts it, and says
    /// whether this is the message the agent asked to be woken at (then notify it).
    /// An agent without a slot is always notified.
    pub fn ring(&self, agent: usize) -> bool {
        self.slot(agent).is_none_or(|s| {
            let count = s.arrivals.fetch_add(1, SeqCst) + 1;
            count == s.target.load(SeqCst)
        })
    }

    /// The recipient: messages counted into its inbox so far (read before draining).
    pub fn arrivals(&self, agent: usize) -> u64 {
        self.slot(agent).map_or(0, |s| s.arrivals.load(SeqCst))
    }

    /// The recipient: asks to be woken when the count reaches `count`; whether it
    /// should sleep (false: it has been reached already, drain again).
    pub fn wake_at(&self, agent: usize, count: u64) -> bool {
        self.slot(agent).is_none_or(|s| ask(s, count).is_some())
    }

    /// The recipient, sleeping on the doorbell itself: asks to be woken when the count
    /// reaches `count` ([`Doorbells::wake_at`]) and, unless it has, waits until a
    /// sender wakes it ([`Doorbells::wake`]), `slice` passes or a signal comes: it polls
    /// first when `pace` says its waits are short ([`Backoff`]), then sleeps. A count
    /// made between the check and the sleep ends the sleep at once (the futex's word is
    /// the count), so the sender that reaches the target cannot be missed.
    pub fn sleep_until(
        &self,
        agent: usize,
        count: u64,
        slice: std::time::Duration,
        pace: &mut Backoff,
    ) {
        if let Some(s) = self.slot(agent)
            && let Some(now) = ask(s, count)
        {
            pace.wait(s, now, |c| c >= count, slice);
        }
    }

    /// Waits on `slot` while its count is still `seen` (read before draining what it
    /// counts), until a nudge wakes it, `slice` passes or a signal comes, polling first
    /// as `pace` says; asks for no target (the slot is shared: [`Doorbells::ticks`]). A
    /// count made after `seen` was read ends the wait at once.
    pub fn sleep_while(
        &self,
        slot: usize,
        seen: u64,
        slice: std::time::Duration,
        pace: &mut Backoff,
    ) {
        if let Some(s) = self.slot(slot)
            && s.arrivals.load(SeqCst) == seen
        {
            pace.wait(s, seen, |c| c != seen, slice);
        }
    }

    /// Wakes whoever sleeps on `agent`'s doorbell ([`Doorbells::sleep_until`]): a
    /// sender whose [`Doorbells::ring`] said so (its count made the sleep's word stale).
    pub fn wake(&self, agent: usize) {
        if let Some(s) = self.slot(agent) {
            wake_sleepers(s);
        }
    }

    /// Wakes `agent` on its doorbell for something that is not a counted message (the
    /// world's word: a peer gone, the run stopped): counts once, so a sleep about to
    /// start on the count read before returns at once, then wakes. An extra count can
    /// only wake the agent early.
    pub fn nudge(&self, agent: usize) {
        if let Some(s) = self.slot(agent) {
            s.arrivals.fetch_add(1, SeqCst);
            wake_sleepers(s);
        }
    }

    /// Marks `agent`'s slot as waited on through its inbox event (a relay standing in
    /// for it): senders then notify that event as well.
    pub fn wait_by_event(&self, agent: usize) {
        if let Some(s) = self.slot(agent) {
            s.by_event.store(1, SeqCst);
        }
    }

    /// Whether `agent`'s slot is waited on through its inbox event (or has no slot).
    pub fn by_event(&self, agent: usize) -> bool {
        self.slot(agent)
            .is_none_or(|s| s.by_event.load(SeqCst) != 0)
    }
}

/// The recipient's half of the contract: stores `target = count`, then reads the count
/// again; the count read if it is still below the target (sleep), else `None`.
fn ask(s: &Slot, count: u64) -> Option<u64> {
    s.target.store(count, SeqCst);
    let now = s.arrivals.load(SeqCst);
    (now < count).then_some(now)
}

/// Wakes whoever sleeps on `s`, after the count that should wake them was made; no
/// system call when nobody sleeps (a waiter still polling sees the count itself).
fn wake_sleepers(s: &Slot) {
    if s.sleepers.load(SeqCst) != 0 {
        futex_wake(futex_word(&s.arrivals));
    }
}

/// At most how long a wait polls its count before it sleeps: a few times what waking
/// a process whose core went idle costs here (a futex round trip across the two cores
/// took 60 us, so one wake-up about 30 us), long enough for most of the waits of a few
/// agents to end while polling (in one run at N = 4, 30531 of the agents' 32962 waits
/// and 4204 of the coordinator's 4715 did), short enough that a poll in vain costs
/// little.
/// The core is given to any other process between polls, so what a poll takes is
/// time nobody else on that core wanted.
pub const SPIN_BUDGET: std::time::Duration = std::time::Duration::from_micros(100);

/// A waiter polls only while its recent waits were shorter than this on average
/// ([`Backoff`]): the waits of a few agents (at N = 4 most end within 100 us), not
/// those of dozens or hundreds sharing two cores (at N = 16 most took 200 us or more
/// and one or two waits per agent polled in a run; at N = 64 none did).
pub const SPIN_WORTH: std::time::Duration = std::time::Duration::from_micros(150);

/// One waiter's recent waits (one per kind of wait: an agent's tick, its peers; the
/// coordinator's commands), which decide whether its next wait polls before it sleeps
/// (see the module doc). It starts as if its waits were long: a waiter polls only
/// once it has seen short ones.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    /// A moving average of the waits' lengths, in nanoseconds (each new wait a
    /// quarter of it).
    recent_ns: u64,
    /// Whether a long wait gives its core away once before it sleeps
    /// ([`Backoff::yielding`]).
    yields: bool,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            recent_ns: 1_000_000,
            yields: false,
        }
    }
}

impl Backoff {
    /// A waiter whose long waits give the core away once before they sleep
    /// ([`yield_once`]): an agent's waits for its peers, whose senders are mostly
    /// runnable on the same cores when the wait begins. (Not its wait for the tick,
    /// which comes only after the world's serial part, nor the world's for the
    /// commands: a yield there is in vain most of the time.)
    pub fn yielding() -> Self {
        Backoff {
            yields: true,
            ..Backoff::default()
        }
    }

    /// Whether the next wait polls before it sleeps.
    pub fn polls(&self) -> bool {
        self.recent_ns < SPIN_WORTH.as_nanos() as u64
    }

    /// A wait that took `took` (from its start until its count moved, or its sleep
    /// ended).
    pub fn record(&mut self, took: std::time::Duration) {
        let took = u64::try_from(took.as_nanos()).unwrap_or(u64::MAX);
        self.recent_ns = (self.recent_ns / 4)
            .saturating_mul(3)
            .saturating_add(took / 4);
    }

    /// Waits while `s`'s count is `seen` (read last, and short of what the wait needs:
    /// `done` of a count says whether it is enough): polls it first if recent waits
    /// were short; else, for a [`Backoff::yielding`] waiter, gives the core away once
    /// ([`yield_once`]) and is done if the count is by then; then sleeps at most
    /// `slice` on the count read last. Records how long it took.
    fn wait(
        &mut self,
        s: &Slot,
        seen: u64,
        done: impl Fn(u64) -> bool,
        slice: std::time::Duration,
    ) {
        let began = std::time::Instant::now();
        let mut last = seen;
        let ended = if self.polls() {
            poll(&s.arrivals, seen, began + SPIN_BUDGET)
        } else if self.yields {
            last = yield_once(&s.arrivals);
            done(last)
        } else {
            false
        };
        if !ended {
            // Counted as a sleeper before the count is read for the last time: a
            // sender that counts after that read sees the sleeper and wakes it.
            s.sleepers.fetch_add(1, SeqCst);
            futex_wait(futex_word(&s.arrivals), last as u32, slice);
            s.sleepers.fetch_sub(1, SeqCst);
        }
        self.record(began.elapsed());
    }
}

/// Polls `count` until it is no longer `seen` (true) or `until` passes (false), giving
/// the core to any other process that can run on it after every look.
///
/// Why after every look rather than after a run of spins: the processes of a run
/// outnumber the cores, and the one a poll waits for may be waiting for this very core.
/// Against 64 spins between yields (one binary, an environment switch, `step_seconds`
/// after one `simulate`): N = 4 median 0.81 (8 rounds) and 0.86 (6 rounds), N = 16
/// 0.92 (4 rounds); 256 spins took 1.22 times as long (6 rounds).
fn poll(count: &AtomicU64, seen: u64, until: std::time::Instant) -> bool {
    loop {
        if count.load(SeqCst) != seen {
            return true;
        }
        // Safety: a plain system call without arguments.
        unsafe { libc::sched_yield() };
        if std::time::Instant::now() >= until {
            return count.load(SeqCst) != seen;
        }
    }
}

/// Gives the core to the processes that can run on it, once, then reads `count`.
///
/// Why before a long wait for peers sleeps: in a lockstep step the agents a wait
/// needs are mostly runnable on the same two cores (the tick woke them all), and by
/// the time the others there have had their turn the count is often where the wait
/// needs it. Then nobody sleeps and nobody wakes anyone: no futex call on either side,
/// no wake-up of a halted core. A wait whose count is still short sleeps as before,
/// one system call later.
fn yield_once(count: &AtomicU64) -> u64 {
    // Safety: a plain system call without arguments.
    unsafe { libc::sched_yield() };
    count.load(SeqCst)
}

/// The 32 bits of `count` a futex waits on: its low half.
fn futex_word(count: &AtomicU64) -> *const u32 {
    let at = count as *const AtomicU64 as *const u32;
    // Safety: within the 8 bytes of the count, 4-byte aligned.
    if cfg!(target_endian = "little") {
        at
    } else {
        unsafe { at.add(1) }
    }
}

/// Sleeps while `*word == expected`, at most `slice` (a shared futex: the word is in a
/// mapping shared between processes, so not FUTEX_PRIVATE).
fn futex_wait(word: *const u32, expected: u32, slice: std::time::Duration) {
    let timeout = libc::timespec {
        tv_sec: slice.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: slice.subsec_nanos() as libc::c_long,
    };
    // Safety: `word` points into the live mapping; the kernel only reads it and the
    // timeout. Its result (woken, timed out, interrupted, value changed) needs no
    // handling: the caller drains and checks again either way.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word,
            libc::FUTEX_WAIT,
            expected,
            &timeout as *const libc::timespec,
        )
    };
}

/// Wakes every sleeper on `word`.
fn futex_wake(word: *const u32) {
    // Safety: as in `futex_wait`; waking touches no memory.
    unsafe { libc::syscall(libc::SYS_futex, word, libc::FUTEX_WAKE, i32::MAX) };
}

impl Drop for Doorbells {
    fn drop(&mut self) {
        // Safety: the mapping made in `map`, unmapped once.
        unsafe { libc::munmap(self.slots as *mut libc::c_void, self.bytes) };
    }
}

fn shm_open(prefix: &str, flags: libc::c_int) -> Result<libc::c_int, BusError> {
    let name = std::ffi::CString::new(object_name(prefix)).map_err(|e| BusError::Transport {
        what: "doorbells' name".into(),
        source: Box::new(e),
    })?;
    // Safety: a valid C string; the descriptor is returned to the caller.
    let fd = unsafe { libc::shm_open(name.as_ptr(), flags, 0o600) };
    if fd < 0 {
        return Err(os_error(
            "open the doorbells",
            std::io::Error::last_os_error(),
        ));
    }
    Ok(fd)
}

fn os_error(what: &str, e: std::io::Error) -> BusError {
    BusError::Transport {
        what: what.to_string(),
        source: Box::new(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Unlink(String);
    impl Drop for Unlink {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(format!("/dev/shm{}", object_name(&self.0)));
        }
    }

    fn prefix(tag: &str) -> (String, Unlink) {
        let p = format!("cov_test_{tag}_{}_", std::process::id());
        (p.clone(), Unlink(p))
    }

    #[test]
    fn a_recipient_is_rung_once_when_its_last_awaited_message_lands() {
        let (p, _u) = prefix("once");
        let world = Doorbells::create(&p, 3).unwrap();
        let (me, peer) = (world, Doorbells::open(&p, 3).unwrap());
        let seen = me.arrivals(1);
        assert!(me.wake_at(1, seen + 3), "nothing has come yet: sleep");
        let rings: Vec<bool> = (0..5).map(|_| peer.ring(1)).collect();
        assert_eq!(rings, [false, false, true, false, false]);
        assert_eq!(me.arrivals(1), 5);
        // Other agents' slots are their own.
        assert_eq!(me.arrivals(0), 0);
        peer.ring(0);
        assert_eq!((me.arrivals(0), me.arrivals(1)), (1, 5));
    }

    #[test]
    fn a_target_already_reached_means_do_not_sleep() {
        let (p, _u) = prefix("reached");
        let bells = Doorbells::create(&p, 2).unwrap();
        let seen = bells.arrivals(0);
        bells.ring(0);
        bells.ring(0);
        assert!(!bells.wake_at(0, seen + 2));
        assert!(bells.wake_at(0, seen + 3));
        // An agent beyond the slots is always rung, and never sleeps on a count.
        assert!(bells.ring(7));
        assert!(bells.wake_at(7, 1));
        // The world's slot is the last, its own.
        assert_eq!(bells.world(), 2);
        let seen = bells.arrivals(bells.world());
        assert!(bells.wake_at(bells.world(), seen + 2));
        assert_eq!([bells.ring(2), bells.ring(2)], [false, true]);
        assert_eq!(bells.arrivals(0), 2, "agent 0's count is untouched");
    }

    #[test]
    fn concurrent_senders_ring_exactly_once_at_the_target() {
        let (p, _u) = prefix("race");
        let bells = Doorbells::create(&p, 1).unwrap();
        for round in 0..200u64 {
            let seen = bells.arrivals(0);
            let senders = 4;
            bells.wake_at(0, seen + senders);
            let rung: u32 = std::thread::scope(|s| {
                let handles: Vec<_> = (0..senders)
                    .map(|_| {
                        let b = Doorbells::open(&p, 1).unwrap();
                        s.spawn(move || u32::from(b.ring(0)))
                    })
                    .collect();
                handles.into_iter().map(|h| h.join().unwrap()).sum()
            });
            assert_eq!(rung, 1, "round {round}");
        }
    }

    #[test]
    fn a_sleeper_on_the_doorbell_wakes_at_its_target_and_not_before() {
        let (p, _u) = prefix("futex");
        let me = Doorbells::create(&p, 2).unwrap();
        let slice = std::time::Duration::from_secs(20);
        // Reached already: no sleep at all.
        me.ring(1);
        let t = std::time::Instant::now();
        me.sleep_until(1, 1, slice, &mut Backoff::default());
        assert!(t.elapsed() < slice / 4);
        // Two senders in another thread; the sleeper wakes at the second's word.
        let seen = me.arrivals(1);
        let t = std::time::Instant::now();
        std::thread::scope(|s| {
            s.spawn(|| {
                let peer = Doorbells::open(&p, 2).unwrap();
                std::thread::sleep(std::time::Duration::from_millis(50));
                assert!(!peer.ring(1));
                std::thread::sleep(std::time::Duration::from_millis(50));
                assert!(peer.ring(1));
                peer.wake(1);
            });
            while me.arrivals(1) < seen + 2 {
                me.sleep_until(1, seen + 2, slice, &mut Backoff::default());
            }
        });
        assert!(
            t.elapsed() < slice / 4,
            "woken, not timed out: {:?}",
            t.elapsed()
        );
        // Nobody rings: the slice ends the sleep.
        let t = std::time::Instant::now();
        me.sleep_until(
            1,
            me.arrivals(1) + 1,
            std::time::Duration::from_millis(30),
            &mut Backoff::default(),
        );
        assert!(t.elapsed() >= std::time::Duration::from_millis(25));
        // A zero slice never blocks.
        me.sleep_until(
            1,
            me.arrivals(1) + 1,
            std::time::Duration::ZERO,
            &mut Backoff::default(),
        );
    }

    /// A waiter polls only once its recent waits were short, and stops as soon as
    /// they are long again; it starts as if they were long.
    #[test]
    fn a_waiter_polls_only_while_its_recent_waits_were_short() {
        let us = std::time::Duration::from_micros;
        let mut pace = Backoff::default();
        assert!(!pace.polls(), "a new waiter sleeps at once");
        for _ in 0..20 {
            pace.record(us(30));
        }
        assert!(pace.polls(), "after short waits: {pace:?}");
        // Waits of a crowded run (hundreds of microseconds) end the polling within a
        // few waits, and one long wait among short ones does not start it.
        pace.record(us(1000));
        assert!(!pace.polls(), "{pace:?}");
        for _ in 0..20 {
            pace.record(us(400));
        }
        pace.record(us(10));
        assert!(!pace.polls(), "{pace:?}");
        // A wait that slept its whole slice saturates nothing.
        pace.record(std::time::Duration::MAX);
        assert!(!pace.polls());
    }

    /// A peers' wait that gives its core away before it sleeps ([`Backoff::yielding`])
    /// loses no wake-up: whether the sender's last message lands before the yield ends
    /// (then the wait does not sleep), between the yield and the sleep (the sleep's
    /// count is stale and returns at once) or during the sleep (the sender wakes it),
    /// the wait ends with the target reached, well within its 20 s slice.
    #[test]
    fn a_yield_before_a_sleep_loses_no_wake_up() {
        let (p, _u) = prefix("yield");
        let me = Doorbells::create(&p, 2).unwrap();
        let mut pace = Backoff::yielding();
        assert!(!pace.polls(), "a long wait: yields, then sleeps");
        for round in 0..50u64 {
            let seen = me.arrivals(0);
            let peer = Doorbells::open(&p, 2).unwrap();
            let sender = std::thread::spawn(move || {
                for _ in 0..3 {
                    if peer.ring(0) {
                        peer.wake(0);
                    }
                    if round % 2 == 0 {
                        std::thread::yield_now();
                    }
                }
            });
            let slice = std::time::Duration::from_secs(20);
            let began = std::time::Instant::now();
            while me.arrivals(0) < seen + 3 {
                me.sleep_until(0, seen + 3, slice, &mut pace);
            }
            let took = began.elapsed();
            assert!(
                took < std::time::Duration::from_secs(10),
                "round {round}: {took:?}"
            );
            sender.join().unwrap();
            pace = Backoff::yielding();
        }
    }

    /// A waiter whose waits are long sleeps on the futex, without polling: over three
    /// waits of 40 ms its thread used a small part of that time on the CPU (a poll in
    /// every wait would use at least a budget each, a poll in a loop all 120 ms).
    /// With a sender that always woke, this fails if the sleeper count were missing
    /// (the wake skipped: each wait would run to its 20 s slice).
    #[test]
    fn a_waiter_of_long_waits_sleeps_and_is_woken_though_wakes_skip_nobody() {
        let (p, _u) = prefix("long");
        let me = Doorbells::create(&p, 1).unwrap();
        let slice = std::time::Duration::from_secs(20);
        let mut pace = Backoff::default();
        let (cpu, wall) = std::thread::scope(|s| {
            s.spawn(|| {
                let peer = Doorbells::open(&p, 1).unwrap();
                for k in 1..=3 {
                    std::thread::sleep(std::time::Duration::from_millis(40));
                    if peer.ring(0) {
                        peer.wake(0);
                    }
                    assert_eq!(peer.arrivals(0), k);
                }
            });
            let (cpu, wall) = (thread_cpu(), std::time::Instant::now());
            for k in 1..=3 {
                while me.arrivals(0) < k {
                    me.sleep_until(0, k, slice, &mut pace);
                }
                assert_eq!(me.slot(0).unwrap().sleepers.load(SeqCst), 0);
            }
            (thread_cpu() - cpu, wall.elapsed())
        });
        assert!(!pace.polls(), "{pace:?}");
        assert!(wall < slice / 4, "woken, not timed out: {wall:?}");
        assert!(
            cpu < std::time::Duration::from_millis(20),
            "{cpu:?} on the CPU in {wall:?} of waits"
        );
    }

    /// The calling thread's CPU time.
    fn thread_cpu() -> std::time::Duration {
        let mut t = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // Safety: `t` is written by the call.
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
        std::time::Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
    }

    /// A waiter of short waits polls: its count moved by another thread within the
    /// budget ends the wait with nobody asleep, so the sender's wake-up is skipped;
    /// and a poll in vain ends in a sleep that the sender's wake ends.
    #[test]
    fn a_waiter_of_short_waits_polls_and_sleeps_when_the_poll_is_in_vain() {
        let (p, _u) = prefix("short");
        let me = Doorbells::create(&p, 1).unwrap();
        let slice = std::time::Duration::from_secs(20);
        let mut pace = Backoff::default();
        for _ in 0..20 {
            pace.record(std::time::Duration::from_micros(20));
        }
        assert!(pace.polls());
        // The count already moved: the poll sees it at once.
        me.ring(0);
        let t = std::time::Instant::now();
        me.sleep_while(0, 0, slice, &mut pace);
        assert!(t.elapsed() < slice / 4);
        // Nobody counts for 300 ms, far past the budget: the wait goes to sleep, is
        // counted a sleeper, and the nudge wakes it.
        let seen = me.arrivals(0);
        let t = std::time::Instant::now();
        std::thread::scope(|s| {
            s.spawn(|| {
                let peer = Doorbells::open(&p, 1).unwrap();
                let slot = peer.slot(0).unwrap();
                while slot.sleepers.load(SeqCst) == 0 {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
                std::thread::sleep(std::time::Duration::from_millis(300));
                peer.nudge(0);
            });
            while me.arrivals(0) == seen {
                me.sleep_while(0, seen, slice, &mut pace);
            }
        });
        assert!(t.elapsed() < slice / 4, "woken: {:?}", t.elapsed());
        assert!(!pace.polls(), "a long wait ends the polling: {pace:?}");
    }

    #[test]
    fn a_nudge_before_the_sleep_is_not_lost() {
        let (p, _u) = prefix("nudge");
        let me = Doorbells::create(&p, 1).unwrap();
        let target = me.arrivals(0) + 1;
        // The world's word lands between the agent's drain and its sleep: the sleep
        // must not wait for the slice.
        Doorbells::open(&p, 1).unwrap().nudge(0);
        let t = std::time::Instant::now();
        me.sleep_until(
            0,
            target,
            std::time::Duration::from_secs(20),
            &mut Backoff::default(),
        );
        assert!(t.elapsed() < std::time::Duration::from_secs(5));
    }

    #[test]
    fn a_file_left_by_a_run_of_the_same_name_is_cleared() {
        let (p, _u) = prefix("stale");
        let old = Doorbells::create(&p, 2).unwrap();
        old.ring(1);
        old.wait_by_event(1);
        drop(old);
        let new = Doorbells::create(&p, 2).unwrap();
        assert_eq!(new.arrivals(1), 0);
        assert!(!new.by_event(1));
    }

    #[test]
    fn a_slot_a_relay_stands_in_for_is_woken_by_event() {
        let (p, _u) = prefix("byevent");
        let bells = Doorbells::create(&p, 2).unwrap();
        assert!(!bells.by_event(0) && !bells.by_event(1));
        Doorbells::open(&p, 2).unwrap().wait_by_event(1);
        assert!(!bells.by_event(0) && bells.by_event(1));
        assert!(bells.by_event(9), "no slot: by event");
    }

    /// Agents waiting for their ticks sleep on the ticks' slot and are all woken by
    /// one nudge; a sleep on a count already passed returns at once.
    #[test]
    fn one_nudge_of_the_ticks_slot_wakes_every_agent_waiting_for_its_tick() {
        let (p, _u) = prefix("ticks");
        let world = Doorbells::create(&p, 3).unwrap();
        let slice = std::time::Duration::from_secs(20);
        let seen = world.arrivals(world.ticks());
        let sleepers: Vec<_> = (0..3)
            .map(|_| {
                let p = p.clone();
                std::thread::spawn(move || {
                    let mine = Doorbells::open(&p, 3).unwrap();
                    let started = std::time::Instant::now();
                    mine.sleep_while(mine.ticks(), seen, slice, &mut Backoff::default());
                    started.elapsed()
                })
            })
            .collect();
        std::thread::sleep(std::time::Duration::from_millis(50));
        // A peer's message, on an agent's own slot, wakes none of them.
        world.nudge(0);
        std::thread::sleep(std::time::Duration::from_millis(50));
        assert!(
            sleepers.iter().all(|s| !s.is_finished()),
            "a peer's count woke a sleeper"
        );
        world.nudge(world.ticks());
        for s in sleepers {
            assert!(
                s.join().unwrap() < slice / 4,
                "not woken by the ticks' nudge"
            );
        }
        let started = std::time::Instant::now();
        world.sleep_while(world.ticks(), seen, slice, &mut Backoff::default());
        assert!(
            started.elapsed() < slice / 4,
            "slept on a count already passed"
        );
    }

    #[test]
    fn a_short_file_and_a_missing_one_are_refused() {
        let (p, _u) = prefix("short");
        let _bells = Doorbells::create(&p, 2).unwrap();
        assert!(Doorbells::open(&p, 64).is_err());
        assert!(Doorbells::open("cov_no_such_run_", 1).is_err());
    }
}
