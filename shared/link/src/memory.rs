//! The in-memory link: every agent's [`AgentDriver`] in the world's process, messages
//! passed through queues. The reference engine is the world-side stepper on this link,
//! so `simulate` runs exactly the driver and stepper that the processes run.
//!
//! Contract: nothing is encoded (wire sizes are 0) and nothing is lost. The world's
//! `collect` runs the live drivers in id order, each until its queues are empty, pass
//! after pass, until every awaited output is in. Liveness is exact: a pass in which no
//! driver could take anything means the peers still awaited will never send (they
//! are not live), and the next pass tells the waiting drivers they are gone.

use crate::driver::{AgentDriver, DriverConfig, advance};
use crate::link::{
    AgentLink, Collected, CoordinatorLink, Inbound, JoinRequest, LinkError, LinkEvent, Missing,
    Start, Wait,
};
use crate::proto::{AgentId, FromAgent, PeerMessage, ToAgent};
use crate::traffic::Kind;
use coverage_core::agent::{AgentConfig, AgentCore};
use std::collections::VecDeque;
use std::time::Instant;

/// The queues between the drivers and the world.
#[derive(Debug, Default)]
struct Hub {
    to_agent: Vec<VecDeque<ToAgent>>,
    peers: Vec<VecDeque<PeerMessage>>,
    to_world: Vec<(AgentId, FromAgent)>,
    /// Set after a pass in which no driver took anything.
    stuck: bool,
    /// Which agents have a live driver.
    live: Vec<bool>,
    /// Events taken in the current pass.
    taken: usize,
}

/// One agent's end of the hub.
struct End<'a> {
    id: AgentId,
    hub: &'a mut Hub,
}

impl AgentLink for End<'_> {
    fn send_peers(&mut self, to: &[AgentId], msg: &PeerMessage) -> Result<(), LinkError> {
        for &j in to {
            self.hub.peers[j].push_back(msg.clone());
        }
        Ok(())
    }

    fn send_world(&mut self, msg: &FromAgent) -> Result<(), LinkError> {
        self.hub.to_world.push((self.id, msg.clone()));
        Ok(())
    }

    fn recv(&mut self, wait: Wait<'_>) -> Result<Option<Inbound>, LinkError> {
        let got = match wait {
            Wait::Tick | Wait::World => self.hub.to_agent[self.id]
                .pop_front()
                .map(|m| Inbound::World(m, 0)),
            Wait::Peers { expected, .. } => match self.hub.peers[self.id].pop_front() {
                Some(m) => Some(Inbound::Peer(m, 0)),
                // Nothing moves: those awaited that are not live will never send. (A
                // live one always gets its tick here, so it is only ever late.)
                None if self.hub.stuck => {
                    let gone: Vec<AgentId> = expected
                        .iter()
                        .copied()
                        .filter(|&j| !self.hub.live[j])
                        .collect();
                    (!gone.is_empty()).then_some(Inbound::Gone(gone))
                }
                None => None,
            },
            // What is queued, world first (the in-memory engine has no wall clock of
            // its own: it never waits).
            Wait::Until(_) => match self.hub.to_agent[self.id].pop_front() {
                Some(m) => Some(Inbound::World(m, 0)),
                None => self.hub.peers[self.id]
                    .pop_front()
                    .map(|m| Inbound::Peer(m, 0)),
            },
        };
        self.hub.taken += usize::from(got.is_some());
        Ok(got)
    }

    fn wire_size(&self, _kind: Kind) -> usize {
        0
    }
}

/// The in-memory link of a run of `agents` agents, all configured with `config`.
#[derive(Debug)]
pub struct Memory {
    hub: Hub,
    drivers: Vec<Option<AgentDriver>>,
    config: AgentConfig,
    network: std::sync::Arc<crate::netfault::NetFaults>,
}

impl Memory {
    /// `agents` agents of `config`, their messages subject to `network`'s faults.
    pub fn new(agents: usize, config: AgentConfig, network: crate::netfault::NetFaults) -> Memory {
        Memory {
            hub: Hub {
                to_agent: vec![VecDeque::new(); agents],
                peers: vec![VecDeque::new(); agents],
                live: vec![false; agents],
                ..Hub::default()
            },
            drivers: (0..agents).map(|_| None).collect(),
            config,
            network: std::sync::Arc::new(network),
        }
    }

    /// The driver of `agent`, while it is live.
    pub fn driver(&self, agent: AgentId) -> Option<&AgentDriver> {
        self.drivers.get(agent).and_then(Option::as_ref)
    }

    /// One pass: every live driver until its queues are empty; whether any took
    /// anything.
    fn pass(&mut self) -> Result<bool, LinkError> {
        self.hub.taken = 0;
        for (id, slot) in self.drivers.iter_mut().enumerate() {
            if let Some(d) = slot {
                let mut end = End {
                    id,
                    hub: &mut self.hub,
                };
                advance(d, &mut end).map_err(|e| LinkError::Agent {
                    agent: id,
                    source: Box::new(e),
                })?;
            }
        }
        Ok(self.hub.taken > 0)
    }

    fn clear(&mut self, agent: AgentId) {
        self.hub.to_agent[agent].clear();
        self.hub.peers[agent].clear();
    }
}

impl CoordinatorLink for Memory {
    fn start(
        &mut self,
        agents: &[(AgentId, u32)],
        _step: usize,
    ) -> Result<Vec<(AgentId, Start)>, LinkError> {
        let mut out = Vec::with_capacity(agents.len());
        for &(agent, incarnation) in agents {
            let config = DriverConfig {
                id: agent,
                incarnation,
                pid: 0,
                agents: self.drivers.len(),
                arena: self.config.arena,
                count_traffic: false,
                network: self.network.clone(),
            };
            self.clear(agent);
            self.hub.live[agent] = true;
            self.drivers[agent] = Some(AgentDriver::new(
                config,
                AgentCore::new(agent, self.config.clone()),
            ));
            out.push((agent, Start::Ready { pid: 0 }));
        }
        Ok(out)
    }

    fn kill(&mut self, agent: AgentId, _step: usize) -> Result<bool, LinkError> {
        self.clear(agent);
        self.hub.live[agent] = false;
        Ok(self.drivers[agent].take().is_some())
    }

    fn set_network(
        &mut self,
        faults: &std::sync::Arc<crate::netfault::NetFaults>,
        _epoch: u32,
    ) -> Result<(), LinkError> {
        // Drivers started from now on hold them; live ones get them with their tick.
        self.network = faults.clone();
        Ok(())
    }

    fn admit(&mut self, join: &JoinRequest, _step: usize) -> Result<(), LinkError> {
        Err(LinkError::Fleet(format!(
            "agent {}: nothing joins an in-memory run from outside",
            join.agent
        )))
    }

    fn events(&mut self, _alive: &[bool]) -> Result<Vec<LinkEvent>, LinkError> {
        Ok(Vec::new())
    }

    fn send(&mut self, agent: AgentId, msg: &ToAgent) -> Result<usize, LinkError> {
        if self.drivers[agent].is_some() {
            self.hub.to_agent[agent].push_back(msg.clone());
        }
        Ok(0)
    }

    fn collect(
        &mut self,
        step: u64,
        expected: &[(AgentId, u32)],
        _until: Instant,
    ) -> Result<Collected, LinkError> {
        self.hub.stuck = false;
        let mut answered = vec![false; self.drivers.len()];
        loop {
            let progressed = self.pass()?;
            for (a, _) in &self.hub.to_world {
                answered[*a] = true;
            }
            let pending = expected
                .iter()
                .any(|&(id, _)| self.drivers[id].is_some() && !answered[id]);
            if !pending || (!progressed && self.hub.stuck) {
                break;
            }
            self.hub.stuck = !progressed;
        }
        let mut out = Collected::default();
        for (id, msg) in std::mem::take(&mut self.hub.to_world) {
            let for_step = match &msg {
                FromAgent::Output(o) => o.step == step,
                FromAgent::Central(c) => c.step == step,
            };
            out.received.push((id, 0));
            if for_step && expected.iter().any(|&(a, _)| a == id) {
                out.from.push((id, msg));
            } else {
                out.dropped.push(id);
            }
        }
        for &(id, _) in expected {
            if !out.from.iter().any(|(a, _)| *a == id) {
                out.missing.push((id, Missing::Silent));
            }
        }
        Ok(out)
    }

    fn shut_down(&mut self) -> Result<Vec<AgentId>, LinkError> {
        for d in &mut self.drivers {
            *d = None;
        }
        self.hub.live.iter_mut().for_each(|l| *l = false);
        Ok(Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::Tick;
    use coverage_core::agent::{OwnPose, Reading};
    use coverage_core::controller::Controller;
    use coverage_core::geom::{Mat2, Vec2};
    use coverage_core::target::TargetBelief;
    use std::time::Duration;

    fn tick(step: u64, me: AgentId, linked: Vec<AgentId>) -> ToAgent {
        ToAgent::Tick(Box::new(Tick {
            step,
            t: 0.0,
            pose: OwnPose {
                point: Vec2::new(-1.0 + 0.7 * me as f64, 0.2),
                heading: 0.0,
            },
            reading: Reading::Told(TargetBelief {
                position: Vec2::new(1.2, 0.0),
                velocity: Vec2::zeros(),
                cov: Mat2::identity() * 0.05,
                cov_rate: Mat2::zeros(),
            }),
            linked,
            range: None,
            incarnation: 0,
            pid: 0,
            newest_incarnation: 0,
            network_epoch: 0,
            network: None,
        }))
    }

    #[test]
    fn drivers_waiting_for_an_agent_that_never_sends_are_told_it_is_gone() {
        let mut m = Memory::new(
            3,
            crate::driver::tests::config(Controller::TvdD(1)),
            Default::default(),
        );
        m.start(&[(0, 0), (1, 0), (2, 0)], 0).unwrap();
        assert!(m.kill(2, 0).unwrap());
        // Both survivors are told agent 2 is linked (a stale view): they must not hang.
        m.send(0, &tick(0, 0, vec![1, 2])).unwrap();
        m.send(1, &tick(0, 1, vec![0, 2])).unwrap();
        let until = Instant::now() + Duration::from_secs(1);
        let got = m.collect(0, &[(0, 0), (1, 0)], until).unwrap();
        assert!(got.missing.is_empty(), "{:?}", got.missing);
        assert_eq!(got.from.len(), 2);
        for (_, msg) in &got.from {
            let FromAgent::Output(out) = msg else {
                panic!("an output: {msg:?}");
            };
            assert_eq!(out.report.heard, 1);
        }
        // A killed agent's queue takes nothing.
        assert_eq!(m.send(2, &tick(1, 2, vec![])).unwrap(), 0);
        assert!(m.driver(2).is_none());
    }
}
