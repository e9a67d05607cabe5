//! The gateway as a J1939 node, in the lockstep simulation (the plant's virtual ECUs claim
//! their addresses and send DM1): its claim comes first and gates every other frame; a
//! higher-priority NAME silences it for good; wrong or missing devices keep it from arming;
//! DM1 from the valve driver or the engine trips it; its own DM1 carries its faults; it
//! answers identification requests. Plus the 64-bit fault set through every path.

mod common;

use common::*;
use drivers::claim::{ClaimMessage, Request};
use drivers::dm1::Dm1;
use drivers::ident::{ComponentId, SoftwareId};
use drivers::link::{ModeRequest, OperatingMode, Telemetry};
use drivers::tp::BamReceiver;
use drivers::{CanFrame, Name};
use gateway_core::record::{Mode, Record, SafetyEvent};
use gateway_core::safety::{Fault, FaultSet};

const GW: u8 = 0x27;

fn claim_of(f: &CanFrame) -> Option<ClaimMessage> {
    ClaimMessage::decode(f).ok()
}

fn trips(log: &Log) -> Vec<(u64, Fault, f64, f64)> {
    log.0
        .iter()
        .filter_map(|r| match r {
            Record::Safety(s) => match s.event {
                SafetyEvent::Tripped {
                    fault,
                    value,
                    limit,
                } => Some((s.t_ns, fault, value, limit)),
                _ => None,
            },
            _ => None,
        })
        .collect()
}

#[test]
fn the_claim_goes_out_first_and_nothing_else_before_it_holds() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.0);
    let mut log = Log::default();
    sim.run_for(1.0, &mut log.sink());
    let tx = tx_after(&log, 0);
    let own = cfg.bus.names.gateway.name().unwrap();
    // The very first frame: Address Claimed from 0x27 with our NAME, to global.
    assert_eq!(
        claim_of(&tx[0].1),
        Some(ClaimMessage::AddressClaimed {
            name: own,
            source: GW,
            destination: 255
        })
    );
    assert_eq!(tx[0].1.id(), 0x18EE_FF27);
    // Nothing else until 250 ms after it.
    let t_claim = tx[0].0;
    let second = tx[1].0;
    assert!(
        second >= t_claim + 250 * MS,
        "second frame {} ms after the claim",
        (second - t_claim) / MS
    );
    assert!(
        tx[1..].iter().all(|(_, f)| claim_of(f).is_none()),
        "one claim only (nobody contended)"
    );
    // Then: a Request for Address Claimed to global, before the first valve command.
    let req = tx
        .iter()
        .position(|(_, f)| Request::decode(f).is_ok_and(|r| r.pgn == 0xEE00))
        .expect("a request for 60928");
    let valve = tx
        .iter()
        .position(|(_, f)| {
            sim.gateway()
                .bus_map()
                .classify(f)
                .is_ok_and(|m| matches!(m, drivers::BusMessage::ValveCommand { .. }))
        })
        .expect("valve commands");
    assert!(req < valve);
    assert!(sim.gateway().address_claimed());
    assert!(
        sim.gateway().peers_verified(),
        "{:?}",
        sim.gateway().peer_names()
    );
    assert!(trips(&log).is_empty(), "{:?}", trips(&log));
    // Held frames were counted, not sent.
    // (three valve frames a tick in the ~12 ticks before the claim held.)
    assert!(sim.gateway().counters().can_tx_unclaimed >= 3 * 12);
}

#[test]
fn a_higher_priority_name_takes_the_address_and_the_gateway_falls_silent() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 2.0, &mut log);
    // A NAME one below ours (higher priority) claims 0x27.
    let own = cfg.bus.names.gateway.name().unwrap();
    let contender = Name::from_raw(own.raw() - 1);
    assert!(contender.has_priority_over(own));
    let t = sim.now_ns() + 5 * MS;
    let claim = ClaimMessage::AddressClaimed {
        name: contender,
        source: GW,
        destination: 255,
    }
    .encode();
    let mut log = Log::default();
    {
        let (gw, out) = sim.gateway_and_outputs();
        gw.handle_can(t, 0, &claim, None, out);
    }
    sim.run_for(1.0, &mut log.sink());
    assert!(!sim.gateway().address_claimed());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(sim.gateway().faults().contains(Fault::AddressLost));
    // The record names the contender.
    let lost = log.0.iter().find_map(|r| match r {
        Record::Safety(s) => match s.event {
            SafetyEvent::AddressLost { address, contender } => Some((address, contender)),
            _ => None,
        },
        _ => None,
    });
    assert_eq!(lost, Some((GW, contender.raw())));
    // From the contending frame on: exactly one frame, Cannot Claim from 254, within 153 ms.
    let tx = tx_after(&log, 0);
    assert_eq!(tx.len(), 1, "{tx:?}");
    assert_eq!(
        claim_of(&tx[0].1),
        Some(ClaimMessage::CannotClaim {
            name: own,
            destination: 255
        })
    );
    assert!(tx[0].0 - t <= 153 * MS + 20 * MS);
    // Not even the shell's safe state at exit.
    assert!(sim.gateway_mut().safe_state_frames().is_none());
    // A reset cannot bring it back.
    let now = sim.now_ns();
    sim.gateway_mut().request_mode(now, ModeRequest::Reset);
    let mut log = Log::default();
    sim.run_for(0.5, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(tx_after(&log, 0).is_empty());
}

#[test]
fn a_device_with_another_name_or_none_keeps_the_gateway_from_arming() {
    // The config expects another NAME at the valve driver's address than the plant claims.
    let mut cfg = demo_cfg();
    let plant_valves = cfg.bus.names.valves;
    cfg.bus.names.valves.identity_number += 1;
    let mut sim =
        gateway_core::sim::Simulation::new(&cfg, pid_law(&cfg), options(&cfg, false)).unwrap();
    // The plant must still claim with the shipped NAME: give it the original table.
    let mut tables = gateway_core::sim::sim_tables(&cfg).unwrap();
    tables.bus.names.valves = plant_valves;
    *sim.machine_mut() = plant::SimulatedMachine::new(&tables).unwrap();
    sim.gateway_mut().request_mode(0, ModeRequest::Run);
    let mut log = Log::default();
    sim.run_for(3.0, &mut log.sink());
    let t = trips(&log);
    assert_eq!(
        t.first().map(|x| (x.1, x.2)),
        Some((Fault::PeerName, 128.0))
    );
    assert!(t[0].0 < 10 * MS, "at the valve driver's first claim: {t:?}");
    assert_ne!(sim.gateway().mode(), Mode::Run);
    let rec = log.0.iter().find_map(|r| match r {
        Record::Safety(s) => match s.event {
            SafetyEvent::PeerName {
                address,
                expected,
                found,
            } => Some((address, expected, found)),
            _ => None,
        },
        _ => None,
    });
    assert_eq!(
        rec,
        Some((
            0x80,
            cfg.bus.names.valves.name().unwrap().raw(),
            plant_valves.name().unwrap().raw()
        ))
    );
    assert!(sim.gateway().u_sent().iter().all(|u| *u == 0.0));

    // The engine's claims never arrive (and it does not answer our request): peer_missing
    // at claim_timeout_ms, and no motion.
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.0);
    sim.set_rx_filter(Some(Box::new(|_, f| {
        !((f.id() & 0xFF) == 0x00 && (f.id() >> 8) & 0x3FF00 == 0xEE00)
    })));
    sim.gateway_mut().request_mode(0, ModeRequest::Run);
    let mut log = Log::default();
    sim.run_for(3.0, &mut log.sink());
    let t = trips(&log);
    assert_eq!(
        t.first().map(|x| (x.1, x.2)),
        Some((Fault::PeerMissing, 0.0))
    );
    let timeout = u64::from(cfg.bus.names.claim_timeout_ms) * MS;
    assert!(
        (timeout..=timeout + 20 * MS).contains(&t[0].0),
        "{} ms",
        t[0].0 / MS
    );
    assert_ne!(sim.gateway().mode(), Mode::Run);
    assert!(sim.gateway().u_sent().iter().all(|u| *u == 0.0));
}

#[test]
fn a_dm1_from_the_valve_driver_is_the_safe_state_within_one_tick() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 2.0, &mut log);
    let mut log = Log::default();
    sim.machine_mut()
        .inject(plant::inject::parse("valves dm1 spn=520300 fmi=3").unwrap());
    sim.run_for(1.0, &mut log.sink());
    let t = trips(&log);
    assert_eq!(
        t.first().map(|x| (x.1, x.2, x.3)),
        Some((Fault::ValveDtc, 520_300.0, 3.0)),
        "{t:?}"
    );
    assert_safe_from(&log, sim.gateway().bus_map(), t[0].0, cfg.period_ns(), 3);
    assert!(
        log.0
            .iter()
            .any(|r| matches!(r, Record::Safety(s) if matches!(s.event,
        SafetyEvent::PeerDtc { address: 0x80, spn: 520_300, fmi: 3, occurrence: 1 })))
    );
    // Two codes go over BAM: the engine this time, read just the same.
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    sim.machine_mut()
        .inject(plant::inject::parse("engine dm1 spn=100 fmi=1").unwrap());
    sim.machine_mut()
        .inject(plant::inject::parse("engine dm1 spn=110 fmi=0").unwrap());
    let mut log = Log::default();
    sim.run_for(1.5, &mut log.sink());
    let codes: Vec<(u32, u8)> = log
        .0
        .iter()
        .filter_map(|r| match r {
            Record::Safety(s) => match s.event {
                SafetyEvent::PeerDtc {
                    address: 0,
                    spn,
                    fmi,
                    ..
                } => Some((spn, fmi)),
                _ => None,
            },
            _ => None,
        })
        .collect();
    assert!(
        codes.contains(&(100, 1)) && codes.contains(&(110, 0)),
        "{codes:?}"
    );
    assert!(sim.gateway().faults().contains(Fault::EngineDtc));
}

/// Our DM1s in `log`, reassembled, with their time.
fn our_dm1s(log: &Log) -> Vec<(u64, Dm1)> {
    let mut bam = BamReceiver::<4>::new();
    let mut v = Vec::new();
    for (t, f) in tx_after(log, 0) {
        if let Ok((GW, d)) = Dm1::decode(&f) {
            v.push((t, d));
        }
        if let Some(r) = bam.handle(t, &f)
            && r.pgn == 65226
        {
            v.push((t, Dm1::decode_payload(r.data).unwrap()));
        }
    }
    v
}

#[test]
fn the_gateway_broadcasts_its_faults_as_dm1() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    sim.run_for(2.0, &mut log.sink());
    // No fault: "no active DTC" once a second.
    let d = our_dm1s(&log);
    assert!((2..=3).contains(&d.len()), "{d:?}");
    assert!(d.iter().all(|(_, m)| m.dtcs.is_empty()));
    // A fault: on the bus at once (within the next tick), with its SPN and FMI, amber lamp.
    let now = sim.now_ns();
    {
        let (gw, out) = sim.gateway_and_outputs();
        gw.state_file_failed(now, out);
    }
    let mut log = Log::default();
    sim.run_for(1.0, &mut log.sink());
    let d = our_dm1s(&log);
    let (t, m) = d.first().expect("a DM1 after the fault");
    assert!(*t - now <= cfg.period_ns(), "{} ms", (*t - now) / MS);
    let (spn, fmi, red) = Fault::StateFile.dtc();
    assert_eq!((spn, fmi, red), (520_448 + 31, 12, false));
    assert_eq!(m.dtcs.as_slice().len(), 1);
    assert_eq!(
        (m.dtcs.as_slice()[0].spn(), m.dtcs.as_slice()[0].fmi()),
        (spn, fmi)
    );
    assert_eq!(m.lamps.amber_warning, drivers::dm1::Lamp::ON);
    // A second fault: two codes, by BAM (TP.CM then TP.DT from 0x27).
    let now = sim.now_ns();
    {
        let (gw, out) = sim.gateway_and_outputs();
        let claim = ClaimMessage::AddressClaimed {
            name: Name::from_raw(cfg.bus.names.valves.name().unwrap().raw() + 7),
            source: 0x80,
            destination: 255,
        }
        .encode();
        gw.handle_can(now, 0, &claim, None, out);
    }
    let mut log = Log::default();
    sim.run_for(1.0, &mut log.sink());
    let tx = tx_after(&log, 0);
    assert!(tx.iter().any(|(_, f)| f.id() == 0x1CEC_FF27), "TP.CM BAM");
    let d = our_dm1s(&log);
    let (t, m) = d.first().expect("a DM1 by BAM");
    assert!(*t - now <= 1_000 * MS);
    let spns: Vec<u32> = m.dtcs.as_slice().iter().map(|c| c.spn()).collect();
    assert_eq!(spns, [520_448 + 31, 520_448 + 34]);
}

#[test]
fn identification_requests_are_answered_with_version_and_commit() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let now = sim.now_ns();
    for pgn in [65242, 65259] {
        let r = Request {
            pgn,
            source: 0xF9,
            destination: GW,
        }
        .encode();
        let (gw, out) = sim.gateway_and_outputs();
        gw.handle_can(now, 0, &r, None, out);
    }
    let mut log = Log::default();
    sim.run_for(2.0, &mut log.sink());
    let mut bam = BamReceiver::<4>::new();
    let mut soft = None;
    let mut comp = None;
    for (t, f) in tx_after(&log, 0) {
        if let Some(r) = bam.handle(t, &f) {
            match r.pgn {
                65242 => soft = Some(SoftwareId::decode_payload(r.data).unwrap()),
                65259 => comp = Some(ComponentId::decode_payload(r.data).unwrap()),
                _ => {}
            }
        }
    }
    let soft = soft.expect("software id");
    let fields: Vec<&str> = soft.fields().collect();
    assert_eq!(
        fields,
        [
            format!("excavator-nmpc gateway {}", env!("CARGO_PKG_VERSION")),
            format!("git {}", gateway_core::core::GIT_COMMIT)
        ]
    );
    let comp = comp.expect("component id");
    assert_eq!(comp.make(), "excavator-nmpc");
    assert!(comp.model().contains(gateway_core::core::GIT_COMMIT));
    assert!(!gateway_core::core::GIT_COMMIT.is_empty());
}

/// The highest fault bit survives the link's wire format, the state file and the log records
/// (JSON out, reader in).
#[test]
fn the_highest_fault_bit_survives_every_path() {
    let top = *Fault::ALL.last().unwrap();
    assert!(top.bit() > u64::from(u32::MAX), "a bit above 31");
    let mut set = FaultSet::EMPTY;
    set.insert(top);
    set.insert(Fault::BoomSensorTimeout);
    // Wire.
    let key = key();
    let sid = drivers::link::SessionId::from_bytes([3; 16]);
    let mut tx = drivers::link::LinkSender::new(
        &key,
        drivers::link::AuthSuite::HmacSha256,
        drivers::link::Direction::GatewayToStation,
        sid,
    );
    let mut rx = drivers::link::LinkReceiver::new(
        &key,
        drivers::link::AuthSuite::HmacSha256,
        drivers::link::Direction::GatewayToStation,
        drivers::link::ReceiverLimits {
            max_age_ns: S,
            max_future_ns: S,
        },
    );
    let t = Telemetry {
        mode: OperatingMode::Faulted,
        q_rad: [0.0; 3],
        qd_rad_s: [0.0; 3],
        u: [0.0; 3],
        engine_rpm: 0.0,
        faults: set.bits(),
        counters: [0; 4],
        goal_id: 0,
        waypoint: 0,
    };
    let mut b = [0u8; drivers::link::MAX_PACKET_LEN];
    let n = tx
        .seal(&drivers::link::LinkMessage::Telemetry(t), 5 * S, &mut b)
        .unwrap();
    let got = rx.open(&mut b[..n], 5 * S).unwrap();
    let drivers::link::LinkMessage::Telemetry(back) = got.msg else {
        panic!("{:?}", got.msg)
    };
    assert_eq!(FaultSet::from_bits(back.faults), set);
    // State file.
    let state = gateway_core::persist::SafetyState {
        status: gateway_core::persist::RunStatus::Clean,
        faults: set,
    };
    let text = gateway_core::persist::render(&state);
    assert!(text.contains(top.name()), "{text}");
    assert_eq!(gateway_core::persist::parse(&text).unwrap().faults, set);
    // Record.
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.1);
    let mut log = Log::default();
    sim.step(&mut log.sink());
    let mut st = log
        .0
        .iter()
        .find_map(|r| match r {
            Record::State(s) => Some(*s),
            _ => None,
        })
        .unwrap();
    st.faults = set.bits();
    let mut json = String::new();
    gateway_core::logging::json::state(&mut json, &st);
    assert!(json.contains(top.name()), "{json}");
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let back = gateway_core::logging::reader::decode_state(&v).unwrap();
    assert_eq!(back.faults, set.bits());
}
