//! Any CAN frame through the BusMap dispatcher (default and a remapped bus), the TSC1 monitor
//! and the encoder unwrapper. Oracle: no panic, and for every decoded message
//! decode(encode(decode(frame))) == decode(frame).
#![no_main]

use drivers::config::BusConfig;
use drivers::encoder::SwingUnwrapper;
use drivers::engine::Tsc1Monitor;
use drivers::inclinometer::InclinometerKind;
use drivers::{BusMap, BusMessage, CanFrame};
use libfuzzer_sys::fuzz_target;

fn maps() -> [BusMap; 2] {
    let mut c = BusConfig::default();
    c.boom_inclinometer.message = InclinometerKind::Ssi;
    c.valves.swing_section = 15;
    c.swing_encoder.counts_per_rev = 1000;
    c.swing_encoder.position_modulus_counts = 1000;
    c.swing_encoder.zero_offset_counts = 999;
    [
        BusMap::new(BusConfig::default()).unwrap(),
        BusMap::new(c).unwrap(),
    ]
}

fn reencode(map: &BusMap, msg: &BusMessage) -> Option<CanFrame> {
    Some(match *msg {
        BusMessage::Slope { sensor, reading } => map.encode_slope(sensor, &reading),
        BusMessage::ValveCommand { joint, command } => map.encode_valve_command(joint, &command),
        BusMessage::EstimatedFlow { joint, flow } => map.encode_estimated_flow(joint, &flow),
        BusMessage::Tsc1(t) => map.encode_tsc1(&t),
        BusMessage::Eec1(e) => map.encode_eec1(&e),
        BusMessage::Payload(p) => map.encode_payload(&p),
        BusMessage::Swing(s) => {
            let e = &map.config().swing_encoder;
            s.raw.encode(
                e.pgn,
                drivers::Tx {
                    priority: e.priority,
                    source: e.source_address,
                },
            )
        }
        BusMessage::Foreign(_) => return None,
    })
}

fuzz_target!(|data: &[u8]| {
    let maps = maps();
    let mut tsc1 = Tsc1Monitor::new();
    let mut unwrap = SwingUnwrapper::new(maps[0].config().swing_encoder);
    // Several frames per input: [flags, id(4), len, data(len)]...
    let mut rest = data;
    while rest.len() >= 6 {
        let ext = rest[0] & 1 != 0;
        let id = u32::from_le_bytes([rest[1], rest[2], rest[3], rest[4]]);
        let id = if ext { id & 0x1FFF_FFFF } else { id & 0x7FF };
        let len = usize::from(rest[5] % 9).min(rest.len() - 6);
        let frame = CanFrame::new(id, ext, &rest[6..6 + len]).unwrap();
        rest = &rest[6 + len..];
        for map in &maps {
            if let Ok(msg) = map.classify(&frame) {
                if let Some(again) = reencode(map, &msg) {
                    assert_eq!(map.classify(&again), Ok(msg), "{frame:?} -> {again:?}");
                }
                if let BusMessage::Swing(s) = msg {
                    let a = unwrap.update(s.raw.position_counts);
                    assert!(a.is_finite());
                }
            }
        }
        let _ = tsc1.check(&frame);
    }
});
