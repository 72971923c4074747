//! Who takes part in a run, decided on the world side once for every transport: the
//! fault plan's kills and restarts, a tool's kill requests, agents that ask to join,
//! and agents whose process the link saw exit. Every change is an [`Event`].
//!
//! Contract: at the start of a step, [`Membership::start_step`] plays, in this order,
//! the plan's events, the link's kill requests, the exits, then the joins; between two
//! steps nothing else changes who is alive, except [`Membership::declare_dead`] for an
//! agent that sent nothing for the step.

use crate::faults::{Action, Cause, FaultPlan};
use coverage_link::link::{CoordinatorLink, JoinRequest, LinkError, LinkEvent, Missing, Start};
use coverage_link::proto::AgentId;
use serde::Serialize;

/// What happened to an agent, as `events.csv` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    /// The world killed the agent (cause: schedule, chaos, command).
    Kill,
    /// The agent left by no one's plan: its process exited, or it sent nothing.
    Dead,
    /// The world started the agent again, with a new incarnation.
    Restart,
    /// An agent started from outside joined.
    Join,
    /// A request or a join that was refused.
    Refused,
    /// `agent` presumed `peer` dead (heard last step, silent now).
    Lost,
    /// `agent` heard the presumed-dead `peer` again.
    Rejoined,
    /// The agent asked for more than its robot can do: the command was bounded.
    Clamped,
    /// No agent is alive from this step on (filed under the last to leave): the cost
    /// is undefined until one comes back.
    #[serde(rename = "no_live_agent")]
    NoLiveAgent,
    /// The agent's process was alive but made no progress past the health timeout
    /// (stopped or stuck): killed, the run goes on without it.
    Hung,
    /// The agent waited, alive, past the health timeout for messages that never came
    /// (lost on the way): told to go on without them.
    Stalled,
    /// A `[[faults.network]]` window starts or ends (filed under its first sender, or
    /// agent 0 when it covers every sender; the detail names it). A window that lasts
    /// to the end of the run has no end row.
    #[serde(rename = "network_fault")]
    NetworkFault,
}

impl EventKind {
    pub fn name(self) -> &'static str {
        match self {
            EventKind::Kill => "kill",
            EventKind::Dead => "dead",
            EventKind::Restart => "restart",
            EventKind::Join => "join",
            EventKind::Refused => "refused",
            EventKind::Lost => "lost",
            EventKind::Rejoined => "rejoined",
            EventKind::Hung => "hung",
            EventKind::Stalled => "stalled",
            EventKind::NoLiveAgent => "no_live_agent",
            EventKind::Clamped => "clamped",
            EventKind::NetworkFault => "network_fault",
        }
    }

    /// Whether the event changes who is alive (and is marked on plots).
    pub fn is_membership(self) -> bool {
        matches!(
            self,
            EventKind::Kill
                | EventKind::Dead
                | EventKind::Hung
                | EventKind::Restart
                | EventKind::Join
        )
    }
}

/// One event of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    pub step: usize,
    pub kind: EventKind,
    pub agent: AgentId,
    pub peer: Option<AgentId>,
    /// The agent's newest incarnation when it happened.
    pub incarnation: Option<u32>,
    pub cause: Option<Cause>,
    pub detail: String,
}

/// Why the membership could not be kept.
#[derive(Debug, thiserror::Error)]
pub enum MembershipError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("agent {agent} did not start: {why}")]
    NotStarted { agent: AgentId, why: String },
}

/// The world's record of who takes part.
#[derive(Debug)]
pub struct Membership {
    plan: FaultPlan,
    /// The newest incarnation started of each agent, and its process id.
    current: Vec<Option<(u32, u32)>>,
    events: Vec<Event>,
    /// Who left the run last (killed, dead or hung).
    last_left: Option<AgentId>,
    /// Network faults asked for live, for the stepper to place.
    net_requests: Vec<coverage_link::netfault::NetFault>,
}

impl Membership {
    pub fn new(plan: FaultPlan) -> Membership {
        Membership {
            current: vec![None; plan.alive().len()],
            plan,
            events: Vec::new(),
            last_left: None,
            net_requests: Vec::new(),
        }
    }

    /// The network faults asked for live since the last call (raw, unchecked).
    pub fn take_net_requests(&mut self) -> Vec<coverage_link::netfault::NetFault> {
        std::mem::take(&mut self.net_requests)
    }

    pub fn alive(&self) -> &[bool] {
        self.plan.alive()
    }

    /// The incarnation the world expects of `agent` (0 before it was started).
    pub fn incarnation(&self, agent: AgentId) -> u32 {
        self.current[agent].map_or(0, |(i, _)| i)
    }

    /// The newest incarnation started of any agent (0 before any was started).
    pub fn newest_incarnation(&self) -> u32 {
        self.current
            .iter()
            .flatten()
            .map(|&(i, _)| i)
            .max()
            .unwrap_or(0)
    }

    /// The process id of `agent`'s newest incarnation (0 when none or in memory).
    pub fn pid(&self, agent: AgentId) -> u32 {
        self.current[agent].map_or(0, |(_, p)| p)
    }

    /// The agent that left the run last (for a swarm-wide event).
    pub fn last_to_leave(&self) -> Option<AgentId> {
        self.last_left
    }

    /// The events since the last call.
    pub fn take_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.events)
    }

    /// Records an event about `agent`.
    pub fn event(
        &mut self,
        step: usize,
        kind: EventKind,
        agent: AgentId,
        peer: Option<AgentId>,
        cause: Option<Cause>,
        detail: String,
    ) {
        let incarnation = self.current.get(agent).and_then(|c| c.map(|(i, _)| i));
        self.events.push(Event {
            step,
            kind,
            agent,
            peer,
            incarnation,
            cause,
            detail,
        });
    }

    /// Starts every agent as incarnation 0 before the first step.
    pub fn start_all<L: CoordinatorLink>(&mut self, link: &mut L) -> Result<(), MembershipError> {
        let all: Vec<(AgentId, u32)> = (0..self.current.len()).map(|i| (i, 0)).collect();
        for (agent, start) in link.start(&all, 0)? {
            match start {
                Start::Ready { pid } => self.current[agent] = Some((0, pid)),
                Start::Failed(why) => return Err(MembershipError::NotStarted { agent, why }),
            }
        }
        link.flush()?;
        Ok(())
    }

    /// Everything that changes who is alive at the start of `step` (see the module doc).
    pub fn start_step<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
    ) -> Result<(), MembershipError> {
        for e in self.plan.due(step) {
            match e.action {
                Action::Kill => self.kill(link, step, e.agent, e.cause, None)?,
                Action::Restart => self.restart(link, step, e.agent, e.cause)?,
            }
        }
        let happened = link.events(self.plan.alive())?;
        for e in &happened {
            match e {
                LinkEvent::KillRequest {
                    agent,
                    restart_after,
                } => self.kill_request(link, step, *agent, *restart_after)?,
                LinkEvent::BadRequest { agent, detail } => {
                    self.refuse_request(step, *agent, detail)
                }
                LinkEvent::NetRequest(f) => self.net_requests.push(f.clone()),
                LinkEvent::Refused { agent, detail } => self.event(
                    step,
                    EventKind::Refused,
                    *agent,
                    None,
                    Some(Cause::Hand),
                    detail.clone(),
                ),
                LinkEvent::Join(_) | LinkEvent::Exited { .. } | LinkEvent::HostLost { .. } => {}
            }
        }
        // Exits before joins: an exit the link saw refers to the process that was
        // the agent until now, never to one admitted below.
        for e in &happened {
            match e {
                LinkEvent::Exited { agent, status } if self.plan.is_alive(*agent) => {
                    self.declare_dead(link, step, *agent, format!("process exited: {status}"))?;
                }
                LinkEvent::HostLost { agent, host } if self.plan.is_alive(*agent) => {
                    self.declare_out(
                        link,
                        step,
                        *agent,
                        EventKind::Dead,
                        Cause::HostLost,
                        format!("its host `{host}` is lost"),
                    )?;
                }
                _ => {}
            }
        }
        for e in &happened {
            if let LinkEvent::Join(j) = e {
                self.join(link, step, j)?;
            }
        }
        link.flush()?;
        Ok(())
    }

    fn refuse_request(&mut self, step: usize, agent: u64, detail: &str) {
        let n = self.current.len();
        // An id outside the run is named in the detail; the row is filed under it only
        // when it is an agent of the run.
        let row = usize::try_from(agent).ok().filter(|&a| a < n).unwrap_or(n);
        self.event(
            step,
            EventKind::Refused,
            row,
            None,
            Some(Cause::Command),
            detail.to_string(),
        );
    }

    fn kill_request<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
        agent: u64,
        restart_after: Option<u32>,
    ) -> Result<(), MembershipError> {
        let n = self.current.len();
        match usize::try_from(agent).ok().filter(|&a| a < n) {
            None => {
                self.refuse_request(step, agent, &format!("kill: no agent {agent} in this run"));
                Ok(())
            }
            Some(j) if !self.plan.is_alive(j) => {
                self.event(
                    step,
                    EventKind::Refused,
                    j,
                    None,
                    Some(Cause::Command),
                    "kill: the agent is not alive".into(),
                );
                Ok(())
            }
            Some(j) => {
                let restart = restart_after.map(|r| step + r.max(1) as usize);
                self.kill(link, step, j, Cause::Command, restart)
            }
        }
    }

    /// Kills `agent` by the world's hand; `restart`: when to start it again, for kills
    /// from outside the plan (the plan schedules its own).
    fn kill<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
        agent: AgentId,
        cause: Cause,
        restart: Option<usize>,
    ) -> Result<(), MembershipError> {
        let was_running = link.kill(agent, step)?;
        self.plan.note_dead(agent, restart.map(|s| (s, cause)));
        self.last_left = Some(agent);
        let detail = match (was_running, restart) {
            (true, Some(r)) => format!("restart at step {r}"),
            (true, None) => String::new(),
            (false, _) => "had already exited".to_string(),
        };
        self.event(step, EventKind::Kill, agent, None, Some(cause), detail);
        Ok(())
    }

    fn restart<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
        agent: AgentId,
        cause: Cause,
    ) -> Result<(), MembershipError> {
        let incarnation = self.current[agent].map_or(0, |(i, _)| i + 1);
        let started = link.start(&[(agent, incarnation)], step)?;
        match started.into_iter().next().map(|(_, s)| s) {
            Some(Start::Ready { pid }) => {
                self.current[agent] = Some((incarnation, pid));
                let detail = if pid == 0 {
                    String::new()
                } else {
                    format!("pid {pid}")
                };
                self.event(step, EventKind::Restart, agent, None, Some(cause), detail);
                Ok(())
            }
            Some(Start::Failed(why)) => {
                self.current[agent] = Some((incarnation, 0));
                self.declare_dead(link, step, agent, format!("restart failed: {why}"))
            }
            None => Err(MembershipError::NotStarted {
                agent,
                why: "the link did not answer the start".into(),
            }),
        }
    }

    fn join<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
        j: &JoinRequest,
    ) -> Result<(), MembershipError> {
        let agent = j.agent;
        let current = self.current[agent].map(|(i, _)| i);
        let newer = current.is_none_or(|c| j.incarnation > c);
        if !self.plan.is_alive(agent) && newer {
            link.admit(j, step)?;
            self.current[agent] = Some((j.incarnation, j.pid));
            self.plan.note_alive(agent);
            self.event(
                step,
                EventKind::Join,
                agent,
                None,
                Some(Cause::Hand),
                format!("pid {}", j.pid),
            );
        } else {
            let why = if self.plan.is_alive(agent) {
                format!(
                    "agent {agent} is alive as incarnation {} (pid {})",
                    self.incarnation(agent),
                    self.pid(agent)
                )
            } else {
                format!(
                    "incarnation {} is not newer than {}",
                    j.incarnation,
                    self.incarnation(agent)
                )
            };
            self.event(
                step,
                EventKind::Refused,
                agent,
                None,
                Some(Cause::Hand),
                format!("pid {}: {why}", j.pid),
            );
        }
        Ok(())
    }

    /// `agent` is out of the run by no one's plan: stopped if it still runs (so it
    /// cannot come back as a zombie), and logged `dead` with `why`.
    pub fn declare_dead<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
        agent: AgentId,
        why: String,
    ) -> Result<(), MembershipError> {
        self.declare_out(link, step, agent, EventKind::Dead, Cause::External, why)
    }

    /// `agent` sent nothing for `step`: out of the run, logged `hung` when the link
    /// found it hung, else `dead`.
    pub fn declare_missing<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
        agent: AgentId,
        missing: &Missing,
    ) -> Result<(), MembershipError> {
        let (kind, cause) = match missing {
            Missing::Hung(_) => (EventKind::Hung, Cause::External),
            Missing::Exited(_) | Missing::Silent => (EventKind::Dead, Cause::External),
            Missing::HostLost(_) => (EventKind::Dead, Cause::HostLost),
        };
        self.declare_out(link, step, agent, kind, cause, missing.to_string())
    }

    fn declare_out<L: CoordinatorLink>(
        &mut self,
        link: &mut L,
        step: usize,
        agent: AgentId,
        kind: EventKind,
        cause: Cause,
        why: String,
    ) -> Result<(), MembershipError> {
        link.kill(agent, step)?;
        self.plan.note_dead(agent, None);
        self.last_left = Some(agent);
        self.event(step, kind, agent, None, Some(cause), why);
        Ok(())
    }
}
