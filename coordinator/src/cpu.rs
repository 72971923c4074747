//! Where a step loop's processor time went: the CPU time (user and system) and the
//! context switches of the processes that ran it, read before the loop's first step
//! and after its last, for the summary's `cpu` block.
//!
//! Contract: a [`Usage`] is a reading of counters that only grow; [`Usage::since`]
//! is what happened between two readings of the same process or thread. An agent
//! process is read from `/proc/<pid>/stat` (its CPU time, every thread, in clock
//! ticks) and `/proc/<pid>/status` (its main thread's context switches: that thread
//! runs the agent, the other only watches it); this process and thread through
//! `getrusage`. A process gone before the second reading is left out, and
//! [`CpuSummary::measured_agents`] says how many were read. Nothing here is timed
//! against a limit: it is for reading a run's price, not for deciding anything.
//!
//! A voluntary switch is a sleep (the thread blocked: an agent waiting for its tick
//! or its peers); an involuntary one is a preemption, or a yield while polling
//! (`sched_yield` leaves the thread runnable, and the kernel counts it so).

use serde::Serialize;

/// CPU time and context switches, as read at one moment.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Usage {
    pub cpu_seconds: f64,
    /// The part of `cpu_seconds` in the kernel.
    pub system_seconds: f64,
    pub voluntary: u64,
    pub involuntary: u64,
}

impl Usage {
    /// What happened since `before` (a reading of the same counters).
    pub fn since(self, before: Usage) -> Usage {
        Usage {
            cpu_seconds: (self.cpu_seconds - before.cpu_seconds).max(0.0),
            system_seconds: (self.system_seconds - before.system_seconds).max(0.0),
            voluntary: self.voluntary.saturating_sub(before.voluntary),
            involuntary: self.involuntary.saturating_sub(before.involuntary),
        }
    }

    /// Process `pid`: its CPU time over all its threads, and its main thread's
    /// switches; `None` when it is gone or its files do not read as expected.
    pub fn of_process(pid: u32) -> Option<Usage> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let (user, system) = cpu_ticks(&stat)?;
        // Safety: sysconf only reads a system constant.
        let per_second = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
        if per_second <= 0 {
            return None;
        }
        let (voluntary, involuntary) = switches(&status)?;
        Some(Usage {
            cpu_seconds: (user + system) as f64 / per_second as f64,
            system_seconds: system as f64 / per_second as f64,
            voluntary,
            involuntary,
        })
    }

    /// The calling thread.
    pub fn of_this_thread() -> Usage {
        rusage(libc::RUSAGE_THREAD)
    }

    /// This process, every thread of it.
    pub fn of_this_process() -> Usage {
        rusage(libc::RUSAGE_SELF)
    }
}

fn rusage(who: libc::c_int) -> Usage {
    // Safety: getrusage writes one struct rusage, which is zeroed plain data.
    let mut r: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(who, &mut r) } != 0 {
        return Usage::default();
    }
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    Usage {
        cpu_seconds: seconds(r.ru_utime) + seconds(r.ru_stime),
        system_seconds: seconds(r.ru_stime),
        voluntary: r.ru_nvcsw as u64,
        involuntary: r.ru_nivcsw as u64,
    }
}

/// `(user, system)` time, in clock ticks, from the text of `/proc/<pid>/stat`: the
/// 14th and 15th fields, counted after the command name (in parentheses, and free to
/// hold spaces and parentheses itself, hence from its last `)`).
fn cpu_ticks(stat: &str) -> Option<(u64, u64)> {
    let after_name = &stat[stat.rfind(')')? + 1..];
    // Fields from the 3rd (state) on: utime is the 14th, stime the 15th.
    let mut fields = after_name.split_ascii_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some((utime, stime))
}

/// `(voluntary, involuntary)` context switches from the text of `/proc/<pid>/status`.
fn switches(status: &str) -> Option<(u64, u64)> {
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().parse().ok())
    };
    Some((
        field("voluntary_ctxt_switches:")?,
        field("nonvoluntary_ctxt_switches:")?,
    ))
}

/// The readings of a set of processes taken before a step loop.
pub struct Before {
    agents: Vec<(u32, Usage)>,
    world: Usage,
    step_loop: Usage,
}

impl Before {
    /// Reads the agent processes `pids`, this process (the world's side: the step
    /// loop, the recorder, the writer) and the calling thread (the step loop's).
    pub fn read(pids: &[u32]) -> Before {
        Before {
            agents: pids
                .iter()
                .filter_map(|&p| Usage::of_process(p).map(|u| (p, u)))
                .collect(),
            world: Usage::of_this_process(),
            step_loop: Usage::of_this_thread(),
        }
    }

    /// The summary block, reading every process again: over `agent_steps` (the live
    /// agents' steps in the loop, summed), `steps` (the loop's steps) and
    /// `step_seconds` of wall time. The figures per agent-step are given only when
    /// they are exact: every agent-step of the loop was one of the processes read at
    /// both ends (none killed, restarted, started by hand or on another host).
    pub fn summary(&self, agent_steps: usize, steps: usize, step_seconds: f64) -> CpuSummary {
        let mut agents = Usage::default();
        let mut measured = 0;
        for &(pid, before) in &self.agents {
            if let Some(now) = Usage::of_process(pid) {
                let d = now.since(before);
                agents.cpu_seconds += d.cpu_seconds;
                agents.system_seconds += d.system_seconds;
                agents.voluntary += d.voluntary;
                agents.involuntary += d.involuntary;
                measured += 1;
            }
        }
        let world = Usage::of_this_process().since(self.world);
        let step_loop = Usage::of_this_thread().since(self.step_loop);
        let whole =
            measured > 0 && measured == self.agents.len() && agent_steps == measured * steps;
        let per_step = |x: f64| (whole && steps > 0).then(|| x / agent_steps as f64);
        let read = measured > 0;
        CpuSummary {
            agent_step_micros: per_step(agents.cpu_seconds * 1e6),
            agents_seconds: read.then_some(agents.cpu_seconds),
            agents_kernel_share: (read && agents.cpu_seconds > 0.0)
                .then(|| agents.system_seconds / agents.cpu_seconds),
            world_seconds: world.cpu_seconds,
            step_loop_seconds: step_loop.cpu_seconds,
            sleeps_per_agent_step: per_step(agents.voluntary as f64),
            yields_per_agent_step: per_step(agents.involuntary as f64),
            busy_cores: busy(agents.cpu_seconds + world.cpu_seconds, step_seconds),
            measured_agents: Some(measured),
        }
    }
}

fn busy(cpu_seconds: f64, step_seconds: f64) -> Option<f64> {
    (step_seconds > 0.0).then(|| cpu_seconds / step_seconds)
}

/// The in-process reference: the step loop's own thread, over `agent_steps` agents'
/// steps (physics, every agent's step and the true cost are all in it), read since
/// `before` (of the same thread), and the process.
pub fn in_process(
    before: Usage,
    process_before: Usage,
    agent_steps: usize,
    step_seconds: f64,
) -> CpuSummary {
    let d = Usage::of_this_thread().since(before);
    let world = Usage::of_this_process().since(process_before);
    CpuSummary {
        agent_step_micros: (agent_steps > 0).then(|| d.cpu_seconds * 1e6 / agent_steps as f64),
        agents_seconds: None,
        agents_kernel_share: None,
        world_seconds: world.cpu_seconds,
        step_loop_seconds: d.cpu_seconds,
        sleeps_per_agent_step: None,
        yields_per_agent_step: None,
        busy_cores: busy(world.cpu_seconds, step_seconds),
        measured_agents: None,
    }
}

/// `summary.json`'s `cpu`: the processor time of the step loop (start-up and
/// shut-down left out).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CpuSummary {
    /// CPU time per agent and step (us): in a distributed run the agent processes'
    /// (the world's work is in `world_seconds`), in process the step loop's thread,
    /// which does every agent's step and the physics. Their ratio is how much dearer
    /// the same steps are in processes, apart from waiting. A distributed run gives it
    /// (and the sleeps and yields per agent-step) only when every agent-step was of a
    /// process read at both ends of the loop.
    pub agent_step_micros: Option<f64>,
    /// The agent processes of this host, summed (distributed runs).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agents_seconds: Option<f64>,
    /// The part of `agents_seconds` spent in the kernel (their system calls: sleeps,
    /// wake-ups, and the faults of pages first touched).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agents_kernel_share: Option<f64>,
    /// The coordinator's process: its step loop, and in a distributed run its
    /// recorder and writer threads too.
    pub world_seconds: f64,
    /// The step loop's thread alone. In a distributed run it runs while the agents
    /// wait for their ticks (collecting the commands, the physics, the ticks out),
    /// so its time is in every step's.
    pub step_loop_seconds: f64,
    /// Times an agent's main thread slept (blocked waiting), per agent and step: a
    /// TVD-D1 step has three waits (its tick, its peers' states, their round values),
    /// each a sleep unless what it waits for is already there or comes while it polls.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sleeps_per_agent_step: Option<f64>,
    /// Times it gave up its core while runnable (preempted, or yielding while it
    /// polls), per agent and step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub yields_per_agent_step: Option<f64>,
    /// CPU time over wall time: how many of the machine's cores the loop kept busy.
    pub busy_cores: Option<f64>,
    /// Agent processes read at both ends of the loop (one restarted or killed in
    /// between is left out; agents on other hosts or started by hand are not read).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measured_agents: Option<usize>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_ticks_are_read_after_a_command_name_with_spaces_and_parentheses() {
        // pid (comm) state ppid pgrp session tty tpgid flags minflt cminflt majflt
        // cmajflt utime stime ...
        let stat = "4242 (a (b) c) S 1 2 3 4 5 6 7 8 9 10 120 34 0 0 20 0 2 0";
        assert_eq!(cpu_ticks(stat), Some((120, 34)));
        assert_eq!(cpu_ticks("4242 (agent) S 1 2"), None);
        assert_eq!(cpu_ticks("no name here"), None);
    }

    #[test]
    fn the_switches_are_read_by_name() {
        let status = "Name:\tagent\nvoluntary_ctxt_switches:\t17\nnonvoluntary_ctxt_switches:\t3\n";
        assert_eq!(switches(status), Some((17, 3)));
        assert_eq!(switches("Name:\tagent\n"), None);
    }

    /// This process read through /proc agrees with getrusage: the parsing of the real
    /// files, and a reading that grows with work done.
    #[test]
    fn a_process_read_through_proc_shows_the_cpu_time_it_spent() {
        let me = std::process::id();
        let before = Usage::of_process(me).expect("this process's /proc files");
        // 300 ms of this thread's CPU, however long the machine takes to give it.
        let thread = Usage::of_this_thread();
        let started = std::time::Instant::now();
        let mut x = 0u64;
        while Usage::of_this_thread().since(thread).cpu_seconds < 0.3
            && started.elapsed() < std::time::Duration::from_secs(30)
        {
            for _ in 0..10_000 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        }
        let after = Usage::of_process(me).unwrap();
        let spent = after.since(before).cpu_seconds;
        // Clock ticks are 10 ms at most: 300 ms of CPU shows as at least 250.
        assert!(spent >= 0.25, "{spent} s of CPU read for 300 ms of work");
        assert!(Usage::of_this_process().cpu_seconds >= spent);
        assert_eq!(Usage::of_process(u32::MAX), None);
    }

    #[test]
    fn a_thread_that_sleeps_counts_voluntary_switches() {
        let before = Usage::of_this_thread();
        for _ in 0..3 {
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        let d = Usage::of_this_thread().since(before);
        assert!(d.voluntary >= 3, "{d:?}");
    }
}
