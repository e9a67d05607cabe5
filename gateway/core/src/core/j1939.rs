//! The gateway as a J1939 node (J1939-81 network management, J1939-73 DM1, J1939-21 BAM):
//! its own address claim and the gate on every other frame, the check of who is on the bus,
//! DM1 both ways and the identification answers. The state machines are the drivers' sans-I/O
//! ones (`drivers::claimer`, `dm1`, `tp`, `ident`); this file owns how the core uses them.
//!
//! - **Own claim.** The first tick sends Address Claimed with `bus.names.gateway`; until it has
//!   held 250 ms nothing else leaves the core (valve commands, TSC1, payload, the safe state,
//!   DM1, answers): [`Gateway::send`] drops and counts them (`can_tx_unclaimed`). A Request for
//!   Address Claimed gets our claim. A higher-priority NAME on our address: the claimer is
//!   Lost on that frame, nothing is sent from the address again (the shell's safe state at exit
//!   included), Cannot Claim goes out from 254, and [`Fault::AddressLost`] latches with a
//!   `/safety` `address_lost` record naming the contender.
//! - **Peers.** The five devices the gateway reads or commands must claim their `[bus]`
//!   address with their `[bus.names]` NAME. Claims are recorded as they are heard (the devices
//!   claim at power-up, usually before the gateway's own claim holds) and asked for once more
//!   with a Request for 60928 to global as soon as ours holds. Another NAME at an address is
//!   [`Fault::PeerName`] at once; no claim `bus.names.claim_timeout_ms` after the first tick
//!   is [`Fault::PeerMissing`]; a device's Cannot Claim, or a claim of its address by another
//!   NAME, takes its verification away. Motion needs every device verified
//!   ([`Gateway::peers_verified`]), so the gateway never arms without.
//! - **DM1 in.** A DM1 (single frame or BAM) from the valve driver or the engine with active
//!   codes latches [`Fault::ValveDtc`] / [`Fault::EngineDtc`] in the frame's handler (the safe
//!   state goes out at the next tick), the trip naming the first SPN (value) and FMI (limit),
//!   and one `/safety` `peer_dtc` record per code when the list changes.
//! - **DM1 out.** The latched faults as DM1 ([`crate::fault::Fault::dtc`] has the table), at
//!   1 Hz and at once on a change; more than one code by BAM.
//! - **Identification.** Requests for 65242 / 65259 are answered (single frame or BAM, once the
//!   BAM sender is free) with the build's version and git commit; other PGNs requested from
//!   our address alone are NACKed.
//!
//! The persistent conditions (address lost, a wrong or missing peer, active peer codes) trip
//! again at every tick while they hold, so an operator reset cannot re-arm past them.
//! Everything here is fixed-size and allocation-free after construction.

use drivers::claim::{
    Acknowledgment, ClaimMessage, NULL_ADDRESS, PGN_ADDRESS_CLAIMED, PGN_REQUEST, Request,
};
use drivers::claimer::{AddressClaimer, ClaimState};
use drivers::dm1::{DM1_PERIOD_NS, Dm1, Dm1Sender, Dtc, DtcList, Lamp, PGN_DM1};
use drivers::ident::{ComponentId, IDENT_PRIORITY, PGN_COMPONENT_ID, PGN_SOFTWARE_ID, SoftwareId};
use drivers::j1939::GLOBAL_ADDRESS;
use drivers::name::Name;
use drivers::tp::{BAM_DEFAULT_INTERVAL_NS, BamReceiver, BamSender, PGN_TP_CM, PGN_TP_DT};

use super::*;

/// The version the gateway reports (software and component identification).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
/// The git commit it was built from (`build.rs`: 12 hex digits, `-dirty`, or `unknown`; set
/// `EXCAVATOR_GIT_COMMIT` when building from a tarball).
pub const GIT_COMMIT: &str = env!("GATEWAY_BUILD_COMMIT");

/// The devices the gateway checks, in this order everywhere.
pub const PEERS: [&str; 5] = [
    "boom_inclinometer",
    "arm_inclinometer",
    "swing_encoder",
    "valves",
    "engine",
];
/// Indices into [`PEERS`] of the devices whose DM1 the gateway reads.
const DM1_PEERS: [(usize, Fault); 2] = [(3, Fault::ValveDtc), (4, Fault::EngineDtc)];

/// One device the gateway reads or commands.
#[derive(Debug, Clone, Copy)]
struct Peer {
    address: u8,
    expected: Name,
    /// The NAME last heard claiming `address` (`None`: none yet, or it gave the address up).
    heard: Option<Name>,
    /// The active codes of its last DM1 (valve driver and engine only), and whether more were
    /// reported than fit.
    dtcs: DtcList,
    dtc_overflow: bool,
}

impl Peer {
    fn verified(&self) -> bool {
        self.heard == Some(self.expected)
    }
}

/// What the core holds of the J1939 network (see the module docs). About 10 KB, inline.
pub(super) struct J1939 {
    claimer: AddressClaimer,
    /// Claim state at the last look, to notice the change to Claimed / Lost once.
    seen_state: ClaimState,
    dm1_tx: Dm1Sender,
    bam_tx: BamSender,
    bam_rx: BamReceiver<4>,
    peers: [Peer; 5],
    claim_timeout_ns: u64,
    /// The first tick (the time the claim timeout counts from).
    started_ns: Option<u64>,
    /// Our Request for Address Claimed went out (once, when our claim first holds).
    asked: bool,
    /// Identification answers waiting for the BAM sender: software, component.
    ident_due: [bool; 2],
    software: SoftwareId,
    component: ComponentId,
}

impl core::fmt::Debug for J1939 {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("J1939")
            .field("claim", &self.claimer.state())
            .field("peers_heard", &self.peers.map(|p| p.heard.map(Name::raw)))
            .finish_non_exhaustive()
    }
}

impl J1939 {
    /// From the validated `[bus]` table.
    pub(super) fn new(bus: &drivers::BusConfig) -> Result<Self, GatewayError> {
        let bad = |field: &str, e: &dyn core::fmt::Display| {
            GatewayError::Config(crate::error::ConfigError::Table(format!(
                "bus.names.{field}: {e}"
            )))
        };
        let n = &bus.names;
        let own = n.gateway.name().map_err(|e| bad("gateway", &e))?;
        let claimer =
            AddressClaimer::new(own, bus.gateway_address).map_err(|e| bad("gateway", &e))?;
        let table = [
            (&n.boom_inclinometer, bus.boom_inclinometer.source_address),
            (&n.arm_inclinometer, bus.arm_inclinometer.source_address),
            (&n.swing_encoder, bus.swing_encoder.source_address),
            (&n.valves, bus.valves.source_address),
            (&n.engine, bus.engine.source_address),
        ];
        let mut peers = [Peer {
            address: 0,
            expected: Name::from_raw(0),
            heard: None,
            dtcs: DtcList::new(),
            dtc_overflow: false,
        }; 5];
        for (i, (nc, sa)) in table.iter().enumerate() {
            peers[i].address = *sa;
            peers[i].expected = nc.name().map_err(|e| bad(PEERS[i], &e))?;
        }
        let software = SoftwareId::new(&[
            &format!("excavator-nmpc gateway {VERSION}"),
            &format!("git {GIT_COMMIT}"),
        ])
        .map_err(|e| bad("gateway (software id)", &e))?;
        let component = ComponentId::new(
            "excavator-nmpc",
            &format!("gateway {VERSION} git {GIT_COMMIT}"),
            &format!("{:06X}", own.identity_number()),
            "",
        )
        .map_err(|e| bad("gateway (component id)", &e))?;
        Ok(Self {
            claimer,
            seen_state: ClaimState::Claiming,
            dm1_tx: Dm1Sender::new(DM1_PERIOD_NS),
            bam_tx: BamSender::new(BAM_DEFAULT_INTERVAL_NS).map_err(|e| bad("gateway", &e))?,
            bam_rx: BamReceiver::new(),
            peers,
            claim_timeout_ns: u64::from(n.claim_timeout_ms) * MS,
            started_ns: None,
            asked: false,
            ident_due: [false; 2],
            software,
            component,
        })
    }

    fn peer_at(&self, address: u8) -> Option<usize> {
        self.peers.iter().position(|p| p.address == address)
    }
}

impl Gateway {
    /// `true` while our address claim holds: frames other than network management may go out.
    #[must_use]
    pub const fn address_claimed(&self) -> bool {
        self.j1939.claimer.may_send()
    }

    /// Our claim's state.
    #[must_use]
    pub const fn claim_state(&self) -> ClaimState {
        self.j1939.claimer.state()
    }

    /// `true` once every device has claimed its address with the NAME the config expects.
    #[must_use]
    pub fn peers_verified(&self) -> bool {
        self.j1939.peers.iter().all(Peer::verified)
    }

    /// The device check that fails first: `peer_missing` (a device not heard) before
    /// `peer_name` (another NAME).
    pub(super) fn peer_blocker(&self) -> Option<Fault> {
        if self.j1939.peers.iter().any(|p| p.heard.is_none()) {
            Some(Fault::PeerMissing)
        } else if !self.peers_verified() {
            Some(Fault::PeerName)
        } else {
            None
        }
    }

    /// The NAME heard claiming each device's address, in [`PEERS`] order.
    #[must_use]
    pub fn peer_names(&self) -> [Option<u64>; 5] {
        self.j1939.peers.map(|p| p.heard.map(Name::raw))
    }

    /// A network-management frame (our claim, Cannot Claim): the one kind that is not gated on
    /// the claim.
    fn send_nm(&mut self, out: &mut Outputs, now_ns: u64, frame: CanFrame) {
        if out.push_frame(0, frame) {
            self.counters.can_tx += 1;
            out.push_record(Record::CanTx(CanRecord {
                t_ns: now_ns,
                kernel_ts_ns: None,
                bus: 0,
                frame,
            }));
        }
    }

    /// The J1939 part of a received frame. Returns `true` when the frame was a
    /// network-management, transport or DM1 frame (nothing for the estimator).
    pub(super) fn j1939_frame(&mut self, now_ns: u64, frame: &CanFrame, out: &mut Outputs) -> bool {
        let Ok(id) = drivers::J1939Id::from_frame(frame) else {
            return false;
        };
        if let Some(f) = self.j1939.claimer.handle(now_ns, frame) {
            self.send_nm(out, now_ns, f);
        }
        self.claim_changed(now_ns, out);
        let from_dm1_peer = DM1_PEERS
            .iter()
            .any(|(i, _)| self.j1939.peers[*i].address == id.source());
        match id.pgn() {
            PGN_ADDRESS_CLAIMED => {
                if let Ok(m) = ClaimMessage::decode(frame) {
                    self.heard_claim(now_ns, m, out);
                }
                true
            }
            PGN_REQUEST => {
                if let Ok(r) = Request::decode(frame) {
                    self.request(now_ns, r, out);
                }
                true
            }
            PGN_TP_CM | PGN_TP_DT => {
                if from_dm1_peer
                    && let Some(r) = self.j1939.bam_rx.handle(now_ns, frame)
                    && r.pgn == PGN_DM1
                {
                    let source = r.source;
                    match Dm1::decode_payload(r.data) {
                        Ok(dm1) => self.peer_dm1(now_ns, source, &dm1, out),
                        Err(_) => self.counters.can_rx_malformed += 1,
                    }
                }
                true
            }
            // Only the valve driver's and the engine's DM1 concern us (a malformed one of
            // theirs is counted; other nodes' are not ours to judge).
            PGN_DM1 if from_dm1_peer => {
                match Dm1::decode(frame) {
                    Ok((sa, dm1)) => self.peer_dm1(now_ns, sa, &dm1, out),
                    Err(_) => self.counters.can_rx_malformed += 1,
                }
                true
            }
            PGN_DM1 => true,
            _ => false,
        }
    }

    /// The claimer's state moved: to Claimed (ask who is there), or to Lost (latch).
    fn claim_changed(&mut self, now_ns: u64, out: &mut Outputs) {
        let state = self.j1939.claimer.state();
        if state == self.j1939.seen_state {
            return;
        }
        self.j1939.seen_state = state;
        if let ClaimState::Lost { contender } = state {
            // Nothing of ours may follow: a BAM in flight is abandoned (receivers time out).
            self.j1939.bam_tx.abort();
            out.push_record(Record::Safety(SafetyRecord {
                t_ns: now_ns,
                event: SafetyEvent::AddressLost {
                    address: self.j1939.claimer.address(),
                    contender: contender.raw(),
                },
                faults: self.latch.faults().bits(),
            }));
            let sa = f64::from(self.j1939.claimer.address());
            self.trip(now_ns, Trip::new(Fault::AddressLost, sa, sa), out);
        }
    }

    fn heard_claim(&mut self, now_ns: u64, m: ClaimMessage, out: &mut Outputs) {
        match m {
            ClaimMessage::AddressClaimed { name, source, .. } => {
                let Some(i) = self.j1939.peer_at(source) else {
                    return;
                };
                let p = &mut self.j1939.peers[i];
                let changed = p.heard != Some(name);
                p.heard = Some(name);
                let expected = p.expected;
                if name != expected && changed {
                    out.push_record(Record::Safety(SafetyRecord {
                        t_ns: now_ns,
                        event: SafetyEvent::PeerName {
                            address: source,
                            expected: expected.raw(),
                            found: name.raw(),
                        },
                        faults: self.latch.faults().bits(),
                    }));
                }
                if name != expected {
                    let sa = f64::from(source);
                    self.trip(now_ns, Trip::new(Fault::PeerName, sa, sa), out);
                }
            }
            ClaimMessage::CannotClaim { name, .. } => {
                // A device we rely on lost its address: it is no longer there.
                for i in 0..self.j1939.peers.len() {
                    let p = self.j1939.peers[i];
                    if p.heard == Some(name) || p.expected == name {
                        self.j1939.peers[i].heard = None;
                        let sa = f64::from(p.address);
                        self.trip(now_ns, Trip::new(Fault::PeerMissing, sa, sa), out);
                    }
                }
            }
        }
    }

    fn request(&mut self, now_ns: u64, r: Request, out: &mut Outputs) {
        let ours = self.j1939.claimer.address();
        if !r.is_for(ours) {
            return;
        }
        match r.pgn {
            // The claimer answered already.
            PGN_ADDRESS_CLAIMED => {}
            PGN_DM1 => self.j1939.dm1_tx.request_now(),
            PGN_SOFTWARE_ID => self.j1939.ident_due[0] = true,
            PGN_COMPONENT_ID => self.j1939.ident_due[1] = true,
            _ if r.destination == ours && r.source != NULL_ADDRESS => {
                // Asked of us alone for something we do not have: NACK (J1939-21).
                let f = Acknowledgment::nack(&r).encode(ours);
                self.send(out, now_ns, f);
            }
            _ => {}
        }
    }

    fn peer_dm1(&mut self, now_ns: u64, source: u8, dm1: &Dm1, out: &mut Outputs) {
        let Some(&(i, fault)) = DM1_PEERS
            .iter()
            .find(|(i, _)| self.j1939.peers[*i].address == source)
        else {
            return;
        };
        let p = &mut self.j1939.peers[i];
        let changed = p.dtcs != dm1.dtcs || p.dtc_overflow != (dm1.overflow > 0);
        p.dtcs = dm1.dtcs;
        p.dtc_overflow = dm1.overflow > 0;
        if changed {
            for d in dm1.dtcs.as_slice() {
                out.push_record(Record::Safety(SafetyRecord {
                    t_ns: now_ns,
                    event: SafetyEvent::PeerDtc {
                        address: source,
                        spn: d.spn(),
                        fmi: d.fmi(),
                        occurrence: d.occurrence(),
                    },
                    faults: self.latch.faults().bits(),
                }));
            }
        }
        self.peer_dtc_trip(now_ns, i, fault, out);
    }

    fn peer_dtc_trip(&mut self, now_ns: u64, i: usize, fault: Fault, out: &mut Outputs) {
        let p = &self.j1939.peers[i];
        let first = p.dtcs.as_slice().first().copied();
        if let Some(d) = first {
            self.trip(
                now_ns,
                Trip::new(fault, f64::from(d.spn()), f64::from(d.fmi())),
                out,
            );
        } else if p.dtc_overflow {
            self.trip(now_ns, Trip::new(fault, f64::NAN, f64::NAN), out);
        }
    }

    /// Start of a tick: the claim's timers, the peer checks and the persistent conditions.
    pub(super) fn j1939_tick(&mut self, now_ns: u64, out: &mut Outputs) {
        let started = *self.j1939.started_ns.get_or_insert(now_ns);
        if let Some(f) = self.j1939.claimer.poll(now_ns) {
            self.send_nm(out, now_ns, f);
        }
        self.claim_changed(now_ns, out);
        self.j1939.bam_rx.poll(now_ns);
        if self.address_claimed() && !self.j1939.asked {
            // Who is there? Devices that claimed before we listened answer now.
            self.j1939.asked = true;
            let r = Request {
                pgn: PGN_ADDRESS_CLAIMED,
                source: self.j1939.claimer.address(),
                destination: GLOBAL_ADDRESS,
            };
            self.send(out, now_ns, r.encode());
        }
        // Conditions that hold until the bus changes: they trip again after an operator
        // reset (the latch check keeps this to one trip record each).
        if matches!(self.j1939.claimer.state(), ClaimState::Lost { .. })
            && !self.latch.faults().contains(Fault::AddressLost)
        {
            let sa = f64::from(self.j1939.claimer.address());
            self.trip(now_ns, Trip::new(Fault::AddressLost, sa, sa), out);
        }
        let late = now_ns.saturating_sub(started) >= self.j1939.claim_timeout_ns;
        for i in 0..self.j1939.peers.len() {
            let p = self.j1939.peers[i];
            let sa = f64::from(p.address);
            match p.heard {
                Some(n) if n != p.expected && !self.latch.faults().contains(Fault::PeerName) => {
                    self.trip(now_ns, Trip::new(Fault::PeerName, sa, sa), out);
                }
                None if late && !self.latch.faults().contains(Fault::PeerMissing) => {
                    self.trip(now_ns, Trip::new(Fault::PeerMissing, sa, sa), out);
                }
                _ => {}
            }
        }
        if late
            && self.j1939.claimer.state() == ClaimState::Claiming
            && !self.latch.faults().contains(Fault::PeerMissing)
        {
            // Our own claim never held (a lower-priority node keeps contending).
            let sa = f64::from(self.j1939.claimer.address());
            self.trip(now_ns, Trip::new(Fault::PeerMissing, sa, sa), out);
        }
        for (i, fault) in DM1_PEERS {
            if !self.latch.faults().contains(fault) {
                self.peer_dtc_trip(now_ns, i, fault, out);
            }
        }
    }

    /// End of a tick: our DM1, the identification answers and the BAM frames due.
    pub(super) fn j1939_send(&mut self, now_ns: u64, out: &mut Outputs) {
        let sa = self.j1939.claimer.source_address();
        let dm1 = dm1_of(self.latch.faults());
        self.j1939.dm1_tx.set(&dm1);
        if let Some(f) = self.j1939.dm1_tx.poll(now_ns, sa, &mut self.j1939.bam_tx) {
            self.send(out, now_ns, f);
        }
        if let Some(src) = sa {
            for k in 0..2 {
                if !self.j1939.ident_due[k] {
                    continue;
                }
                let (pgn, payload) = if k == 0 {
                    (PGN_SOFTWARE_ID, self.j1939.software.payload())
                } else {
                    (PGN_COMPONENT_ID, self.j1939.component.payload())
                };
                let mut buf = [0u8; drivers::ident::IDENT_CAPACITY];
                let n = payload.len().min(buf.len());
                buf[..n].copy_from_slice(&payload[..n]);
                match drivers::tp::send_pgn(
                    now_ns,
                    pgn,
                    &buf[..n],
                    src,
                    IDENT_PRIORITY,
                    &mut self.j1939.bam_tx,
                ) {
                    Ok(f) => {
                        self.j1939.ident_due[k] = false;
                        self.send(out, now_ns, f);
                    }
                    // The BAM sender is busy (our DM1): answer once it is free.
                    Err(_) => break,
                }
            }
        }
        if let Some(f) = self.j1939.bam_tx.poll(now_ns, sa) {
            self.send(out, now_ns, f);
        }
    }
}

/// The DM1 of a fault set: one DTC per fault in bit order (the first 16 if more are latched,
/// the rest dropped: a DM1 carries at most `drivers::dm1::MAX_DTCS`), the amber lamp on with
/// any fault and the red stop lamp with any fault whose [`Fault::dtc`] says so.
#[must_use]
pub fn dm1_of(faults: crate::safety::FaultSet) -> Dm1 {
    let mut dm1 = Dm1::NONE;
    for f in faults.iter() {
        let (spn, fmi, red) = f.dtc();
        if let Ok(d) = Dtc::new(spn, fmi, 1) {
            let _ = dm1.dtcs.push(d);
        }
        dm1.lamps.amber_warning = Lamp::ON;
        if red {
            dm1.lamps.red_stop = Lamp::ON;
        }
    }
    dm1
}
