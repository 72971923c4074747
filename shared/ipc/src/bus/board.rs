//! Boards ([`PeerRoute::Board`](super::PeerRoute::Board)): iceoryx2 blackboards that hold
//! the newest message of each kind, written once however many read it, read in place.
//!
//! Contract: each board has one writing process for its life (iceoryx2 0.10 keeps a
//! killed writer's claim on each entry): an agent's peer board `board.i` is written by
//! its first incarnation, its tick board `tickboard.i` by the coordinator. The
//! coordinator creates both for every agent and holds them for the run. Every entry
//! starts as a message of sequence number 0, which nobody sends. A reader reads an
//! entry again only once it changed, and takes what it reads only if it is newer than
//! all it took from that writer (what to take is the caller's, below).

use super::*;
use crate::codec::{PeerMsg, TickMsg};
use iceoryx2::port::reader::{BlackboardValue, EntryHandle, Reader};
use iceoryx2::port::writer::{EntryHandleMut, Writer};

pub(super) type BoardFactory =
    iceoryx2::service::port_factory::blackboard::PortFactory<ipc::Service, u32>;

/// A blackboard service `name` of `entries` entries (keys `0..entries`), each starting
/// as `initial`; `limits` (readers, nodes) creates it, `None` opens it.
fn blackboard<T: ZeroCopySend + Copy + std::fmt::Debug + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    entries: u32,
    initial: T,
    limits: Option<(usize, usize)>,
) -> Result<BoardFactory, BusError> {
    let name = ServiceName::new(name).map_err(ipc("service name"))?;
    let b = node.service_builder(&name);
    match limits {
        Some((readers, nodes)) => {
            let mut c = b
                .blackboard_creator::<u32>()
                .max_readers(readers)
                .max_nodes(nodes);
            for key in 0..entries {
                c = c.add::<T>(key, initial);
            }
            c.create().map_err(ipc("create board"))
        }
        None => b
            .blackboard_opener::<u32>()
            .open()
            .map_err(ipc("open board")),
    }
}

/// Agent `i`'s board (`board.<i>`, [`PeerRoute::Board`]): its newest state and round
/// values ([`PeerMsg::board_entry`]), each entry starting as a message of sequence
/// number 0, which no sender sends. `limits` (readers, nodes) creates it; `None` opens
/// it.
pub(super) fn board(
    node: &Node<ipc::Service>,
    i: usize,
    limits: Option<(usize, usize)>,
) -> Result<BoardFactory, BusError> {
    let (name, n) = (format!("board.{i}"), PeerMsg::BOARD_ENTRIES);
    blackboard(node, &name, n, PeerMsg::default(), limits)
}

/// Agent `i`'s tick board (`tickboard.<i>`): entry 0 its step's tick, entry 1 the
/// world's newest word within a step (a `Gone`, naming everyone so far, or the `Stop`),
/// each starting as a message of sequence number 0. Written by the coordinator alone.
pub(super) fn tick_board(
    node: &Node<ipc::Service>,
    i: usize,
    limits: Option<(usize, usize)>,
) -> Result<BoardFactory, BusError> {
    let zero: TickMsg = bytemuck::Zeroable::zeroed();
    blackboard(node, &format!("tickboard.{i}"), 2, zero, limits)
}

/// A board to write: the handles of its entries.
pub(super) struct WriteBoard<T: Copy + ZeroCopySend + 'static> {
    entries: Vec<EntryHandleMut<ipc::Service, u32, T>>,
    _writer: Writer<ipc::Service, u32>,
    _service: BoardFactory,
}

impl<T: Copy + ZeroCopySend + 'static> WriteBoard<T> {
    /// The writer of entries `0..n` of `service` (there is one per board).
    pub(super) fn open(service: BoardFactory, n: u32) -> Result<Self, BusError> {
        let writer = service
            .writer_builder()
            .create()
            .map_err(ipc("board writer"))?;
        let entries = (0..n)
            .map(|k| writer.entry::<T>(&k).map_err(ipc("board entry")))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(WriteBoard {
            entries,
            _writer: writer,
            _service: service,
        })
    }

    /// Writes `value` to entry `k`.
    pub(super) fn write(&self, k: usize, value: T) {
        self.entries[k].update_with_copy(value);
    }
}

/// A board to read, and what each of its entries held when last read: an entry is not
/// read again while it is unchanged.
struct ReadBoard<T: Copy + ZeroCopySend + 'static> {
    entries: Vec<EntryHandle<ipc::Service, u32, T>>,
    last: Vec<Option<BlackboardValue<T>>>,
    _reader: Reader<ipc::Service, u32>,
    _service: BoardFactory,
}

impl<T: Copy + ZeroCopySend + 'static> ReadBoard<T> {
    /// A reader of entries `0..n` of `service`.
    fn open(service: BoardFactory, n: u32) -> Result<Self, BusError> {
        let reader = service
            .reader_builder()
            .create()
            .map_err(ipc("board reader"))?;
        let entries = (0..n)
            .map(|k| reader.entry::<T>(&k).map_err(ipc("board entry")))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ReadBoard {
            last: entries.iter().map(|_| None).collect(),
            entries,
            _reader: reader,
            _service: service,
        })
    }

    /// Entry `k`'s value, if it changed since it was last read.
    fn changed(&mut self, k: usize) -> Option<T> {
        let entry = &self.entries[k];
        if self.last[k]
            .as_ref()
            .is_some_and(|v| entry.is_up_to_date(v))
        {
            return None;
        }
        let value = entry.get();
        let m = *value;
        self.last[k] = Some(value);
        Some(m)
    }
}

/// This agent's tick board, to read: its step's tick and the world's newest word.
pub(super) struct TickBoard {
    board: ReadBoard<TickMsg>,
    /// The newest sequence number taken (or there when this agent joined: a
    /// predecessor's).
    newest: u64,
}

impl TickBoard {
    pub(super) fn open(node: &Node<ipc::Service>, id: usize) -> Result<Self, BusError> {
        let mut board = ReadBoard::<TickMsg>::open(tick_board(node, id, None)?, 2)?;
        let newest = (0..2)
            .filter_map(|k| board.changed(k))
            .map(|m| m.header.seq)
            .max()
            .unwrap_or(0);
        Ok(TickBoard { board, newest })
    }

    /// What changed and is newer than all taken, oldest first, into `out`.
    pub(super) fn fresh(&mut self, out: &mut Vec<TickMsg>) {
        let start = out.len();
        for k in 0..2 {
            if let Some(m) = self.board.changed(k)
                && m.header.seq > self.newest
            {
                out.push(m);
            }
        }
        out[start..].sort_by_key(|m| m.header.seq);
        if let Some(m) = out.last() {
            self.newest = self.newest.max(m.header.seq);
        }
    }
}

/// A peer's board, to read.
pub(super) struct PeerBoard {
    board: ReadBoard<PeerMsg>,
    /// The newest message taken from this peer: (incarnation, sequence number). An
    /// entry not newer holds what was taken already, or what came before it.
    pub(super) newest: (u32, u64),
}

impl PeerBoard {
    pub(super) fn open(node: &Node<ipc::Service>, of: usize) -> Result<Self, BusError> {
        Ok(PeerBoard {
            board: ReadBoard::open(board(node, of, None)?, PeerMsg::BOARD_ENTRIES)?,
            newest: (0, 0),
        })
    }

    /// The message of `phase` of `step` on this board, if the entry changed since it
    /// was last read, is of that step and is newer than all taken from this peer. An
    /// entry of an earlier step is what its peer wrote then, maybe for others (it was
    /// not linked to this agent, or not its neighbour): not a message to this agent,
    /// and not late; its peer has not written this step's yet.
    pub(super) fn fresh(&mut self, step: u64, phase: u32) -> Option<PeerMsg> {
        let m = self.board.changed(PeerMsg::board_entry(phase) as usize)?;
        let h = &m.header;
        (h.tick == step && (h.incarnation, h.seq) > self.newest).then_some(m)
    }
}

/// An agent's end of the boards: its own (its first incarnation's, see the module
/// doc), its tick board, and its peers', each opened the first time a phase awaits
/// that peer.
pub(super) struct AgentBoards {
    pub(super) own: Option<WriteBoard<PeerMsg>>,
    pub(super) ticks: TickBoard,
    /// By peer id; `None` until opened.
    peers: Vec<Option<PeerBoard>>,
}

impl AgentBoards {
    pub(super) fn open(
        node: &Node<ipc::Service>,
        id: usize,
        incarnation: u32,
        agents: usize,
    ) -> Result<Self, BusError> {
        let own = match incarnation {
            0 => Some(WriteBoard::open(
                board(node, id, None)?,
                PeerMsg::BOARD_ENTRIES,
            )?),
            _ => None,
        };
        Ok(AgentBoards {
            own,
            ticks: TickBoard::open(node, id)?,
            peers: (0..agents).map(|_| None).collect(),
        })
    }

    /// Whether peer `j`'s board is open here.
    pub(super) fn has(&self, j: usize) -> bool {
        self.peers.get(j).is_some_and(Option::is_some)
    }

    /// Peer `j`'s board, opened if it is not yet.
    pub(super) fn peer(
        &mut self,
        node: &Node<ipc::Service>,
        j: usize,
    ) -> Result<&mut PeerBoard, BusError> {
        let slot = self.peers.get_mut(j).ok_or_else(|| BusError::Damaged {
            agent: j,
            what: "no such agent in this run".into(),
        })?;
        if slot.is_none() {
            *slot = Some(PeerBoard::open(node, j)?);
        }
        Ok(slot.as_mut().expect("opened above"))
    }
}
