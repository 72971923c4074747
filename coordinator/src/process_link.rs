//! The world's end of a run with one OS process per agent on this host: the iceoryx2
//! coordinator bus plus the fleet of agent processes, behind [`CoordinatorLink`].
//!
//! Liveness: an agent's death is known from its process (the child's exit status, or,
//! for one started by hand, its pid no longer being an agent process). An agent that
//! waits for its peers says so every heartbeat; one that shows no sign of life for the
//! health timeout is hung (stopped, or stuck) and is killed. Either way the agents
//! still waiting are told at once that it is gone, so nobody waits on silence and a
//! step ends only when every live agent has answered. `agents.json` is rewritten
//! whenever the fleet changed, at [`CoordinatorLink::flush`].

use crate::fleet::{Fleet, is_agent_process};
use crate::output::write_json_atomically;
use coverage_ipc::bus::{CoordinatorBus, Received};
use coverage_ipc::codec::{CommandMsg, TickMsg};
use coverage_link::link::{
    Collected, CoordinatorLink, JoinRequest, LinkError, LinkEvent, LinkStats, Missing, Start,
};
use coverage_link::proto::{AgentId, FromAgent, StepOutput, ToAgent};
use coverage_sim::scenario::{Scenario, with_live_network_faults};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// How long a started or restarted agent has to announce itself (at least; a large
/// swarm gets 200 ms more per agent).
const READY_TIMEOUT: Duration = Duration::from_secs(30);

/// How long stopped agents get to exit before they are killed.
const STOP_GRACE: Duration = Duration::from_secs(2);
/// How long an awaited agent may be silent before the kernel is asked whether it
/// exited at every wake of the collection, whatever the count of SIGCHLDs says
/// ([`Fleet::exit_status_now`](crate::fleet::Fleet::exit_status_now)): well past a
/// step's usual length, well within the health window.
const ASK_EXIT_AFTER: Duration = Duration::from_millis(250);

const COMMAND_BYTES: usize = std::mem::size_of::<CommandMsg>();
const TICK_BYTES: usize = std::mem::size_of::<TickMsg>();

pub struct ProcessLink {
    bus: CoordinatorBus,
    fleet: Fleet,
    out: PathBuf,

    /// "I am up" messages of agents nobody waited for (started by hand).
    joins: Vec<JoinRequest>,
    /// Commands of a finished step, of an old incarnation, or READYs out of place.
    stale: usize,
    malformed_reports: usize,
    stale_reports: usize,
    changed: bool,
    /// Agents killed because their channel is damaged, with what the transport said,
    /// until the collection reports them out.
    damaged: Vec<(AgentId, String)>,
    /// The run's `scenario.toml` as it was written at the start (read when network
    /// faults are first added live).
    scenario_text: Option<String>,
    /// The wall clock: each agent's last sign of life (of which incarnation), kept
    /// across gatherings.
    signs: Vec<Option<(u32, Instant)>>,
}

impl ProcessLink {
    pub fn new(bus: CoordinatorBus, fleet: Fleet, out: PathBuf) -> Self {
        ProcessLink {
            bus,
            fleet,
            out,
            joins: Vec::new(),
            stale: 0,
            malformed_reports: 0,
            stale_reports: 0,
            changed: true,
            damaged: Vec::new(),
            scenario_text: None,
            signs: Vec::new(),
        }
    }

    /// The agent processes started on this machine and still in the run.
    pub fn local_agent_pids(&self) -> Vec<u32> {
        self.fleet.local_pids()
    }

    /// The hosts of a run that spans machines.
    pub fn hosts(&self) -> Option<&coverage_hosts::world::Hosts> {
        self.fleet.hosts()
    }

    fn fleet_err(e: anyhow::Error) -> LinkError {
        LinkError::Fleet(format!("{e:#}"))
    }

    /// Waits until each `(agent, incarnation)` of `wanted` has announced itself from
    /// the process started for it, or `deadline`; returns those that did not, with why
    /// (stopping early for one that exited).
    fn wait_ready(
        &mut self,
        wanted: &[(AgentId, u32)],
        deadline: Instant,
        timeout: Duration,
    ) -> Result<Vec<(AgentId, String)>, LinkError> {
        let mut missing: Vec<(AgentId, u32)> = wanted.to_vec();
        loop {
            // Before the drain: a READY that comes after it is counted after this.
            let seen = self.bus.commands_arrived();
            for m in self.bus.receive_commands()? {
                match m {
                    Received::Ready(j) => {
                        let expected_pid = self.fleet.current(j.agent).map(|c| c.pid);
                        let k = missing.iter().position(|&(a, inc)| {
                            a == j.agent && inc == j.incarnation && expected_pid == Some(j.pid)
                        });
                        match k {
                            Some(k) => {
                                missing.swap_remove(k);
                            }
                            None => self.joins.push(j),
                        }
                    }
                    Received::Output { .. } | Received::Alive { .. } => self.stale += 1,
                }
            }
            let mut failed: Vec<(AgentId, String)> = Vec::new();
            for &(a, _) in wanted {
                if let Some(host) = self.fleet.lost_host(a) {
                    failed.push((a, format!("its host `{host}` was lost before it was up")));
                } else if let Some(status) = self.fleet.exit_status(a) {
                    failed.push((a, format!("exited before it was up: {status}")));
                }
            }
            missing.retain(|&(a, _)| failed.iter().all(|(f, _)| *f != a));
            if missing.is_empty() {
                return Ok(failed);
            }
            let now = Instant::now();
            if now >= deadline {
                let logs = self.out.join("logs");
                failed.extend(missing.iter().map(|&(a, _)| {
                    (
                        a,
                        format!("did not start within {timeout:?}; see {}", logs.display()),
                    )
                }));
                return Ok(failed);
            }
            // READYs wake the coordinator each (commands are not awaited here): any
            // count past the one read before the drain.
            self.bus.wait_commands(seen + 1, deadline - now)?;
        }
    }

    /// Whether agent `a`, silent for `silent`, is out of the run, and why: its channel
    /// damaged (it was killed), its host lost, its process exited, or no sign of life
    /// for `health` (hung: killed now). Fails instead on SIGINT/SIGTERM: an interrupted
    /// run's agents stop with it and are not declared out.
    fn out_of_run(
        &mut self,
        a: AgentId,
        silent: Duration,
        health: Duration,
        step: u64,
    ) -> Result<Option<Missing>, LinkError> {
        let damaged = self.damaged.iter().position(|(d, _)| *d == a);
        let why = if let Some(k) = damaged {
            let what = &self.damaged[k].1;
            Missing::Exited(format!("its channel is damaged ({what}); killed"))
        } else if let Some(host) = self.fleet.lost_host(a) {
            Missing::HostLost(host)
        } else if let Some(status) = if silent >= ASK_EXIT_AFTER {
            self.fleet.exit_status_now(a)
        } else {
            self.fleet.exit_status(a)
        } {
            Missing::Exited(status)
        } else if silent >= health {
            Missing::Hung(silent)
        } else {
            return Ok(None);
        };
        // Interrupted: the agents stop because the run does (Ctrl-C reaches them too),
        // not because they failed; nobody is declared out for it.
        self.bus.check_termination()?;
        if let Some(k) = damaged {
            self.damaged.swap_remove(k);
        }
        if matches!(why, Missing::HostLost(_) | Missing::Hung(_)) {
            self.fleet.kill(a, step as usize);
            self.changed = true;
        }
        Ok(Some(why))
    }

    /// Takes the step reports waiting and hands each valid one's detections and
    /// traffic to the output of the same agent, step and incarnation, once. A report
    /// with no such output is refused, unless `keep` names its agent and incarnation
    /// (the wall clock: its output came in an earlier gathering): then it is returned,
    /// to be counted on its own.
    fn attach_reports(
        &mut self,
        got: &mut [(AgentId, Box<StepOutput>)],
        keep: Option<&[(AgentId, u32)]>,
    ) -> Result<Vec<coverage_link::traffic::StepTraffic>, LinkError> {
        let mut apart = Vec::new();
        for r in self.bus.receive_reports()? {
            let Ok(report) = r else {
                self.malformed_reports += 1;
                continue;
            };
            let agent = report.agent as usize;
            let slot = got.iter_mut().find(|(a, o)| {
                *a == agent
                    && o.incarnation == report.incarnation
                    && o.step == report.step
                    && o.traffic.is_none()
            });
            match slot {
                Some((_, out)) => {
                    out.lost = report.lost.iter().map(|&p| p as AgentId).collect();
                    out.rejoined = report.rejoined.iter().map(|&p| p as AgentId).collect();
                    out.traffic = Some(report);
                }
                None if keep.is_some_and(|k| k.contains(&(agent, report.incarnation))) => {
                    apart.push(report)
                }
                None => self.stale_reports += 1,
            }
        }
        Ok(apart)
    }
}

/// What the world tells the agents still waiting in a step once it is irregular:
/// once anyone of it is out (or stalled), agents may hold different pictures of the
/// step, and one may wait for a peer that, deciding from its own, sends it nothing more
/// (the rounds go to the agents each end finds it shares a Voronoi edge with; see
/// `AgentCore::round_peers`). From then on every agent that has answered the step is
/// named to those still waiting as gone from it (it sends nothing more in it), so every
/// wait ends.
///
/// Every word names everyone named so far in the step, not only who is new: a waiting
/// agent's tick queue keeps the newest words, and words come as fast as agents answer
/// (one per answer to every agent still waiting), faster than a busy agent among dozens
/// drains them. A word pushed out unread then loses nothing the next one does not say
/// again. With words of the new names alone, one of them pushed out left its reader
/// waiting for a peer long done, until the health window (in one run of ten of a
/// 64-agent run with six kills, `under_a_radius_agents_killed_mid_step_leave_no_wait_hanging`).
#[derive(Debug, Default)]
struct Irregular {
    on: bool,
    /// Everyone named so far in the step, ascending.
    named: Vec<AgentId>,
}

impl Irregular {
    fn name(&mut self, agents: impl IntoIterator<Item = AgentId>) -> Vec<AgentId> {
        self.named.extend(agents);
        self.named.sort_unstable();
        self.named.dedup();
        self.named.clone()
    }

    /// The word for those still waiting when `gone` are out: them, and, the first
    /// time, every agent that has `answered` so far, with everyone named before.
    fn out(&mut self, gone: &[AgentId], answered: impl Iterator<Item = AgentId>) -> Vec<AgentId> {
        if !self.on {
            self.on = true;
            self.named.extend(answered);
        }
        self.name(gone.iter().copied())
    }

    /// Everyone still waiting was told to go on without the others, when `answered`
    /// had answered: they are named in every later word.
    fn stalled(&mut self, answered: impl Iterator<Item = AgentId>) {
        self.on = true;
        self.name(answered);
    }

    /// The word after a drain in which `answered` came in (with everyone named
    /// before): none while the step is regular.
    fn answered(&mut self, answered: &[AgentId]) -> Option<Vec<AgentId>> {
        (self.on && !answered.is_empty()).then(|| self.name(answered.iter().copied()))
    }

    /// How many more commands should wake the world while `waiting` agents have not
    /// answered: the last of them, or, once irregular, each.
    fn commands_to_wake(&self, waiting: usize) -> u64 {
        if self.on { 1 } else { waiting as u64 }
    }
}

impl CoordinatorLink for ProcessLink {
    fn start(
        &mut self,
        agents: &[(AgentId, u32)],
        step: usize,
    ) -> Result<Vec<(AgentId, Start)>, LinkError> {
        let mut pids = Vec::with_capacity(agents.len());
        for &(agent, incarnation) in agents {
            pids.push(
                self.fleet
                    .spawn(agent, incarnation, step)
                    .map_err(Self::fleet_err)?,
            );
        }
        self.changed = true;
        let timeout = READY_TIMEOUT.max(Duration::from_millis(200) * agents.len() as u32);
        let failed = self.wait_ready(agents, Instant::now() + timeout, timeout)?;
        Ok(agents
            .iter()
            .zip(pids)
            .map(|(&(agent, _), pid)| {
                let start = match failed.iter().find(|(a, _)| *a == agent) {
                    Some((_, why)) => Start::Failed(why.clone()),
                    None => Start::Ready { pid },
                };
                (agent, start)
            })
            .collect())
    }

    fn kill(&mut self, agent: AgentId, step: usize) -> Result<bool, LinkError> {
        self.changed = true;
        Ok(self.fleet.kill(agent, step))
    }

    fn admit(&mut self, join: &JoinRequest, step: usize) -> Result<(), LinkError> {
        self.fleet
            .adopt(join.agent, join.incarnation, join.pid, step);
        self.changed = true;
        Ok(())
    }

    fn events(&mut self, alive: &[bool]) -> Result<Vec<LinkEvent>, LinkError> {
        // Once a step: the main loop is alive, and a SIGINT is seen even when no agent
        // is left to wait for.
        coverage_ipc::guard::pet();
        self.bus.check_termination()?;
        // Across machines, every agent is reached through the coordinator's relay.
        if let Some(why) = self.fleet.hosts().and_then(|h| h.relay_failure()) {
            return Err(LinkError::Transport {
                what: "the relay between this machine and the hosts stopped".into(),
                source: why.into(),
            });
        }
        let mut events = self.bus.receive_control()?;
        for j in std::mem::take(&mut self.joins) {
            if is_agent_process(j.pid, j.agent) {
                events.push(LinkEvent::Join(j));
            } else {
                events.push(LinkEvent::Refused {
                    agent: j.agent,
                    detail: format!("pid {} is not an `agent --id {}` process", j.pid, j.agent),
                });
            }
        }
        for (agent, &live) in alive.iter().enumerate() {
            if !live {
                continue;
            }
            if let Some(host) = self.fleet.lost_host(agent) {
                events.push(LinkEvent::HostLost { agent, host });
            } else if let Some(status) = self.fleet.exit_status(agent) {
                events.push(LinkEvent::Exited { agent, status });
            }
        }
        Ok(events)
    }

    /// A damaged channel to one agent ends that agent, not the run: it is killed, and
    /// the step's collection reports it out with the damage as the cause.
    fn send(&mut self, agent: AgentId, msg: &ToAgent) -> Result<usize, LinkError> {
        let sent = match msg {
            ToAgent::Tick(t) => self.bus.send_tick(agent, t),
            ToAgent::Stop => self.bus.send_stop(agent).map(|()| {
                self.bus.wake_ticked();
                0
            }),
            ToAgent::Gone { step, peers } => self.bus.send_gone(agent, *step, peers).map(|()| 0),
            ToAgent::Central(_) => Err(LinkError::Unsupported("the centralised law's velocities")),
        };
        match sent {
            Err(LinkError::Damaged { agent, what }) => {
                let step = match msg {
                    ToAgent::Tick(t) => Some(t.step),
                    ToAgent::Gone { step, .. } => Some(*step),
                    _ => None,
                };
                if let Some(step) = step {
                    eprintln!("agent {agent}: its tick channel is damaged ({what}); killing it");
                    self.fleet.kill(agent, step as usize);
                    self.changed = true;
                    self.damaged.push((agent, what));
                }
                Ok(0)
            }
            other => other,
        }
    }

    /// Waits until every agent of `expected` has answered or is out: its process
    /// exited, or it showed no sign of life (an output or a heartbeat) for the health
    /// window, `until` less now, since the step began or since its last sign. An agent
    /// found out is killed and the agents still waiting are told at once.
    fn collect(
        &mut self,
        step: u64,
        expected: &[(AgentId, u32)],
        until: Instant,
    ) -> Result<Collected, LinkError> {
        let start = Instant::now();
        let health = until.saturating_duration_since(start);
        let mut out = Collected::default();
        let mut got: Vec<(AgentId, Box<StepOutput>)> = Vec::with_capacity(expected.len());
        let mut last_sign: Vec<(AgentId, Instant)> =
            expected.iter().map(|&(a, _)| (a, start)).collect();
        // When an output last came in: a wait that outlives every output by the health
        // window, with the waiting agents alive, waits for a message that was lost.
        let mut progress = start;
        let mut irregular = Irregular::default();
        let sign = |last_sign: &mut Vec<(AgentId, Instant)>, a: AgentId, at: Instant| {
            if let Some(s) = last_sign.iter_mut().find(|(b, _)| *b == a) {
                s.1 = at;
            }
        };
        loop {
            let now = Instant::now();
            // Before the drain: a command still awaited after it is counted after this.
            let seen = self.bus.commands_arrived();
            let mut answered = Vec::new();
            for m in self.bus.receive_commands()? {
                match m {
                    Received::Ready(j) => self.joins.push(j),
                    Received::Alive { agent, incarnation } => {
                        // Only the awaited incarnation's heartbeat keeps it from being hung.
                        if expected.contains(&(agent, incarnation)) {
                            sign(&mut last_sign, agent, now);
                        }
                    }
                    Received::Output { agent, output } => {
                        out.received.push((agent, COMMAND_BYTES));
                        let wanted = output.step == step
                            && expected.contains(&(agent, output.incarnation))
                            && got.iter().all(|(a, _)| *a != agent);
                        if wanted {
                            sign(&mut last_sign, agent, now);
                            progress = now;
                            got.push((agent, output));
                            answered.push(agent);
                        } else {
                            out.dropped.push(agent);
                            self.stale += 1;
                        }
                    }
                }
            }
            let waiting: Vec<AgentId> = expected
                .iter()
                .map(|&(a, _)| a)
                .filter(|a| got.iter().all(|(g, _)| g != a))
                .filter(|a| out.missing.iter().all(|(m, _)| m != a))
                .collect();
            if waiting.is_empty() {
                break;
            }
            if let Some(done) = irregular.answered(&answered) {
                for &b in &waiting {
                    self.bus.send_gone(b, step, &done)?;
                    out.sent.push((b, TICK_BYTES));
                }
            }
            let mut gone = Vec::new();
            for &a in &waiting {
                let silent = last_sign
                    .iter()
                    .find(|(b, _)| *b == a)
                    .map_or(Duration::ZERO, |(_, t)| now.saturating_duration_since(*t));
                if let Some(why) = self.out_of_run(a, silent, health, step)? {
                    out.missing.push((a, why));
                    gone.push(a);
                }
            }
            if !gone.is_empty() {
                let word = irregular.out(&gone, got.iter().map(|(a, _)| *a));
                for &b in waiting.iter().filter(|b| !gone.contains(b)) {
                    self.bus.send_gone(b, step, &word)?;
                    out.sent.push((b, TICK_BYTES));
                }
                progress = now;
                continue;
            }
            if now.saturating_duration_since(progress) >= health {
                // Everyone still waiting is alive (heartbeating) and nothing has moved
                // for the health window: tell each to go on without the others.
                for &b in &waiting {
                    let others: Vec<AgentId> = expected
                        .iter()
                        .map(|&(a, _)| a)
                        .filter(|&a| a != b)
                        .collect();
                    self.bus.send_gone(b, step, &others)?;
                    out.sent.push((b, TICK_BYTES));
                    out.stalled.push(b);
                }
                // Later words name everyone who had answered too, should this one
                // be pushed out unread.
                irregular.stalled(got.iter().map(|(a, _)| *a));
                progress = now;
                continue;
            }
            // Woken once, by the last awaited command (or a READY, or the slice's end);
            // once the step is irregular, by each command, to name its agent at once.
            let awaited = irregular.commands_to_wake(waiting.len());
            self.bus
                .wait_commands(seen + awaited, health.min(Duration::from_millis(100)))?;
        }
        self.attach_reports(&mut got, None)?;
        out.from = got
            .into_iter()
            .map(|(a, o)| (a, FromAgent::Output(o)))
            .collect();
        Ok(out)
    }

    fn gather(
        &mut self,
        step: u64,
        expected: &[(AgentId, u32)],
        until: Instant,
        health: Duration,
    ) -> Result<Collected, LinkError> {
        let mut out = Collected::default();
        let mut got: Vec<(AgentId, Box<StepOutput>)> = Vec::new();
        let start = Instant::now();
        for &(a, inc) in expected {
            if self.signs.len() <= a {
                self.signs.resize(a + 1, None);
            }
            // A new incarnation's silence counts from its first awaited step.
            if self.signs[a].is_none_or(|(i, _)| i != inc) {
                self.signs[a] = Some((inc, start));
            }
        }
        loop {
            let now = Instant::now();
            let seen = self.bus.commands_arrived();
            for m in self.bus.receive_commands()? {
                match m {
                    Received::Ready(j) => self.joins.push(j),
                    Received::Alive { agent, incarnation } => {
                        if expected.contains(&(agent, incarnation)) {
                            self.signs[agent] = Some((incarnation, now));
                        }
                    }
                    Received::Output { agent, output } => {
                        out.received.push((agent, COMMAND_BYTES));
                        if output.step <= step && expected.contains(&(agent, output.incarnation)) {
                            self.signs[agent] = Some((output.incarnation, now));
                            out.arrivals.push((agent, now));
                            got.push((agent, output));
                        } else {
                            out.dropped.push(agent);
                            self.stale += 1;
                        }
                    }
                }
            }
            for &(a, _) in expected {
                if out.missing.iter().any(|(m, _)| *m == a) {
                    continue;
                }
                let silent =
                    self.signs[a].map_or(Duration::ZERO, |(_, t)| now.saturating_duration_since(t));
                if let Some(why) = self.out_of_run(a, silent, health, step)? {
                    out.missing.push((a, why));
                }
            }
            if now >= until {
                break;
            }
            // The wall clock takes each command as it comes.
            self.bus
                .wait_commands(seen + 1, (until - now).min(Duration::from_millis(100)))?;
        }
        // Reports: onto their outputs when these came now, else counted on their own.
        out.reports = self.attach_reports(&mut got, Some(expected))?;
        out.from = got
            .into_iter()
            .map(|(a, o)| (a, FromAgent::Output(o)))
            .collect();
        Ok(out)
    }

    /// The faults go to `network.json` in the run folder (atomically, before any tick
    /// that names the new epoch): each agent reads it when a tick's epoch is new to it.
    fn set_network(
        &mut self,
        faults: &std::sync::Arc<coverage_link::netfault::NetFaults>,
        epoch: u32,
    ) -> Result<(), LinkError> {
        let path = self.out.join(coverage_ipc::runfile::RunFile::NETWORK);
        let json = serde_json::to_string_pretty(faults.as_ref())
            .map_err(LinkError::transport("cannot state the network faults"))?
            + "\n";
        crate::output::write_atomically(&path, json.as_bytes()).map_err(Self::fleet_err)?;
        // Agents on other machines read their host's copy: the same text.
        if let Some(hosts) = self.fleet.hosts_mut() {
            hosts.set_network(epoch, &json).map_err(Self::fleet_err)?;
        }
        // The scenario as played: its own faults, then those added live, so
        // `simulate RUN/scenario.toml` (and an agent started from now on) plays them.
        let scenario = self.out.join(coverage_ipc::runfile::RunFile::SCENARIO);
        let base = match &self.scenario_text {
            Some(t) => t.clone(),
            None => {
                let t = std::fs::read_to_string(&scenario).map_err(LinkError::transport(
                    format!("cannot read {}", scenario.display()),
                ))?;
                self.scenario_text = Some(t.clone());
                t
            }
        };
        let own = Scenario::parse(&base, &scenario)
            .map_err(LinkError::transport(format!("{}", scenario.display())))?
            .faults
            .network
            .faults
            .len();
        let text = with_live_network_faults(&base, &faults.faults[own.min(faults.faults.len())..])
            .map_err(LinkError::transport("cannot state the live network faults"))?;
        crate::output::write_atomically(&scenario, text.as_bytes()).map_err(Self::fleet_err)
    }

    fn flush(&mut self) -> Result<(), LinkError> {
        if self.changed {
            write_json_atomically(&self.out.join("agents.json"), &self.fleet.info())
                .map_err(Self::fleet_err)?;
            self.changed = false;
        }
        Ok(())
    }

    fn ticks_sent(&mut self) -> Result<(), LinkError> {
        self.bus.wake_ticked();
        Ok(())
    }

    fn stats(&self) -> LinkStats {
        LinkStats {
            stale_commands: self.stale + self.bus.dropped_commands.get(),
            malformed_reports: self.malformed_reports,
            stale_reports: self.stale_reports,
            unauthenticated: self.bus.unauthenticated.get(),
            replayed: self.bus.replayed.get(),
        }
    }

    fn shut_down(&mut self) -> Result<Vec<AgentId>, LinkError> {
        for (agent, _) in self.fleet.info().iter().map(|m| (m.id, ())) {
            let _ = self.bus.send_stop(agent);
        }
        // Whoever waits for its tick: on the ticks' doorbell, all at once.
        self.bus.wake_ticked();
        let _ = write_json_atomically(&self.out.join("agents.json"), &self.fleet.info());
        Ok(self.fleet.shut_down(STOP_GRACE))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_regular_step_names_nobody_done_and_wakes_on_the_last_command() {
        let mut w = Irregular::default();
        assert_eq!(w.answered(&[3, 4]), None);
        assert_eq!(w.commands_to_wake(5), 5);
    }

    #[test]
    fn once_an_agent_is_out_every_answer_is_named_to_those_waiting() {
        let mut w = Irregular::default();
        // Agent 7 died while 1 and 2 had answered: the word names all three.
        assert_eq!(w.out(&[7], [1, 2].into_iter()), vec![1, 2, 7]);
        assert_eq!(w.commands_to_wake(5), 1);
        // From then on each answer is named, with everyone named before.
        assert_eq!(w.answered(&[4]), Some(vec![1, 2, 4, 7]));
        assert_eq!(w.answered(&[]), None);
        assert_eq!(w.out(&[8], [1, 2, 4].into_iter()), vec![1, 2, 4, 7, 8]);
    }

    /// A waiting agent keeps only the newest words: whichever of a step's words it
    /// reads last names everyone any earlier word named.
    #[test]
    fn every_word_says_again_what_the_words_before_it_said() {
        let mut w = Irregular::default();
        let mut words = vec![w.out(&[30], [3].into_iter())];
        for a in [5, 6, 9, 2] {
            words.extend(w.answered(&[a]));
        }
        words.push(w.out(&[31], std::iter::empty()));
        for (k, word) in words.iter().enumerate() {
            for earlier in &words[..k] {
                assert!(
                    earlier.iter().all(|a| word.contains(a)),
                    "{word:?} misses {earlier:?}"
                );
            }
        }
        assert_eq!(words.last().unwrap(), &vec![2, 3, 5, 6, 9, 30, 31]);
    }

    #[test]
    fn a_stall_makes_the_step_irregular_too() {
        let mut w = Irregular::default();
        w.stalled([4].into_iter());
        assert_eq!(w.answered(&[0]), Some(vec![0, 4]));
    }
}
