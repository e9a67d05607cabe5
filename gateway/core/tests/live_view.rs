//! The live view against a client written to the Foxglove WebSocket protocol specification
//! (github.com/foxglove/ws-protocol, `docs/spec.md`; the SDK's server negotiates it as the
//! subprotocol `foxglove.sdk.v1`): the handshake, `serverInfo`, `advertise` with each
//! channel's encoding and schema, `subscribe`, and binary message data (opcode 1, u32
//! subscription id, u64 log time, payload), decoded: JSON against the log's schemas, and
//! `/tf` as protobuf `foxglove.FrameTransforms` whose chain must put the grapple where
//! `/state` says it is.
//!
//! The records come from the simulated machine paced at 1x wall-clock time, so the rates the
//! client sees are the ones a person in Foxglove sees. A second client subscribes to
//! everything with a tiny receive buffer and never reads: the first one must still get its
//! rates, and the tick side must never find the queue full.

mod common;

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use prost::Message as _;
use serde_json::{Value, json};
use tokio::net::TcpSocket;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;

use drivers::link::ModeRequest;
use gateway_core::live::{LiveOptions, LiveServer, LiveSink};
use gateway_core::logging::schema;
use gateway_core::record::Record;

type Ws = tokio_tungstenite::WebSocketStream<tokio::net::TcpStream>;

/// The subprotocol of the SDK's server (the spec's `foxglove.websocket.v1`, renamed).
const SUBPROTOCOL: &str = "foxglove.sdk.v1";
const RATE_HZ: f64 = 10.0;
const CAN_FPS: u32 = 100;
/// Message time = this + the record's simulated time.
const OFFSET_NS: u64 = 1_700_000_000_000_000_000;

/// A channel as advertised.
#[derive(Debug, Clone)]
struct Chan {
    id: u64,
    topic: String,
    encoding: String,
    schema_name: String,
    schema: String,
    schema_encoding: String,
}

/// Connects with `SO_RCVBUF` = `rcvbuf` (if given) and reads `serverInfo` and the first
/// `advertise`.
async fn connect(addr: SocketAddr, rcvbuf: Option<u32>) -> (Ws, Value, Vec<Chan>) {
    let sock = TcpSocket::new_v4().unwrap();
    if let Some(n) = rcvbuf {
        sock.set_recv_buffer_size(n).unwrap();
    }
    let tcp = sock.connect(addr).await.unwrap();
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_static(SUBPROTOCOL),
    );
    let (mut ws, resp) = tokio_tungstenite::client_async(req, tcp).await.unwrap();
    assert_eq!(
        resp.headers()
            .get("sec-websocket-protocol")
            .and_then(|v| v.to_str().ok()),
        Some(SUBPROTOCOL)
    );
    let mut info = None;
    let mut chans = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(5);
    while info.is_none() || chans.is_empty() {
        let left = deadline.saturating_duration_since(Instant::now());
        let m = tokio::time::timeout(left, ws.next())
            .await
            .expect("serverInfo and advertise within 5 s")
            .expect("socket open")
            .unwrap();
        let Message::Text(t) = m else { continue };
        let v: Value = serde_json::from_str(&t).unwrap();
        match v["op"].as_str() {
            Some("serverInfo") => info = Some(v),
            Some("advertise") => {
                for c in v["channels"].as_array().unwrap() {
                    chans.push(Chan {
                        id: c["id"].as_u64().unwrap(),
                        topic: c["topic"].as_str().unwrap().into(),
                        encoding: c["encoding"].as_str().unwrap().into(),
                        schema_name: c["schemaName"].as_str().unwrap().into(),
                        schema: c["schema"].as_str().unwrap_or_default().into(),
                        schema_encoding: c["schemaEncoding"].as_str().unwrap_or_default().into(),
                    });
                }
            }
            _ => {}
        }
    }
    (ws, info.unwrap(), chans)
}

/// Subscribes to `topics`; subscription id i+1 is `topics[i]`.
async fn subscribe(ws: &mut Ws, chans: &[Chan], topics: &[&str]) -> BTreeMap<u32, String> {
    let mut subs = Vec::new();
    let mut ids = BTreeMap::new();
    for (i, t) in topics.iter().enumerate() {
        let c = chans
            .iter()
            .find(|c| c.topic == *t)
            .unwrap_or_else(|| panic!("{t} not advertised"));
        let id = u32::try_from(i).unwrap() + 1;
        subs.push(json!({"id": id, "channelId": c.id}));
        ids.insert(id, c.topic.clone());
    }
    ws.send(Message::text(
        json!({"op": "subscribe", "subscriptions": subs}).to_string(),
    ))
    .await
    .unwrap();
    ids
}

/// What the reading client got on one topic.
#[derive(Debug, Default)]
struct Got {
    /// Log times, ns.
    times: Vec<u64>,
    /// Decoded JSON payloads (JSON channels).
    json: Vec<Value>,
    /// Raw payloads (protobuf channels).
    raw: Vec<Vec<u8>>,
}

impl Got {
    /// Messages per second of message time, over the span between the first and the last.
    fn rate_hz(&self) -> f64 {
        let (Some(a), Some(b)) = (self.times.first(), self.times.last()) else {
            return 0.0;
        };
        (self.times.len() as f64 - 1.0) / ((b - a) as f64 * 1e-9)
    }
}

/// Reads message data for `d`.
async fn read_for(ws: &mut Ws, subs: &BTreeMap<u32, String>, d: Duration) -> BTreeMap<String, Got> {
    let mut got: BTreeMap<String, Got> = BTreeMap::new();
    let end = Instant::now() + d;
    loop {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        let Ok(m) = tokio::time::timeout(left, ws.next()).await else {
            break;
        };
        let Message::Binary(b) = m.expect("socket open").unwrap() else {
            continue;
        };
        assert_eq!(b[0], 1, "opcode: message data");
        let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
        let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
        let topic = subs.get(&sub).expect("a subscription we made");
        let g = got.entry(topic.clone()).or_default();
        g.times.push(t);
        let payload = &b[13..];
        if topic == "/tf" || topic == "/scene" {
            g.raw.push(payload.to_vec());
        } else {
            g.json
                .push(serde_json::from_slice(payload).expect("JSON payload"));
        }
    }
    got
}

/// The demo's machine and PID, paced at 1x: `settle_s` at rest, then the task's goal for
/// `move_s`. Every record goes to `sink`; returns the records offered per kind and the
/// longest `offer` call.
fn feed(sink: &LiveSink, settle_s: f64, move_s: f64) -> (BTreeMap<&'static str, u64>, Duration) {
    let cfg = common::demo_cfg();
    let mut sim = gateway_core::sim::Simulation::new(
        &cfg,
        common::pid_law(&cfg),
        common::options(&cfg, false),
    )
    .unwrap();
    let mut offered: BTreeMap<&'static str, u64> = BTreeMap::new();
    let mut worst = Duration::ZERO;
    let wall0 = Instant::now();
    let sim0 = sim.now_ns();
    let mut step = |sim: &mut gateway_core::sim::Simulation| {
        sim.step(&mut |r| {
            let t = Instant::now();
            sink.offer(r);
            worst = worst.max(t.elapsed());
            let k = match r {
                Record::State(_) => "state",
                Record::Safety(_) => "safety",
                Record::CanRx(_) => "can_rx",
                _ => "other",
            };
            *offered.entry(k).or_default() += 1;
        });
        let due = wall0 + Duration::from_nanos(sim.now_ns() - sim0);
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
    };
    let period = cfg.period_ns();
    let ticks = |s: f64| (s * 1e9 / period as f64) as u64;
    for _ in 0..ticks(settle_s) {
        step(&mut sim);
    }
    let now = sim.now_ns();
    sim.gateway_mut().set_goal(now, common::task().goal);
    sim.gateway_mut().request_mode(now, ModeRequest::Run);
    for _ in 0..ticks(move_s) {
        step(&mut sim);
    }
    (offered, worst)
}

fn pin_of(tfs: &foxglove::schemas::FrameTransforms) -> [f64; 3] {
    // The chain machine → upper → boom → arm → grapple, composed from the grapple up.
    let mut p = [0.0f64; 3];
    for tf in tfs.transforms.iter().rev() {
        let q = tf.rotation.unwrap();
        let t = tf.translation.unwrap();
        let (x, y, z, w) = (q.x, q.y, q.z, q.w);
        let c = [
            2.0 * (y * p[2] - z * p[1]),
            2.0 * (z * p[0] - x * p[2]),
            2.0 * (x * p[1] - y * p[0]),
        ];
        p = [
            p[0] + w * c[0] + (y * c[2] - z * c[1]) + t.x,
            p[1] + w * c[1] + (z * c[0] - x * c[2]) + t.y,
            p[2] + w * c[2] + (x * c[1] - y * c[0]) + t.z,
        ];
    }
    p
}

#[test]
fn a_protocol_client_gets_every_channel_decoded_at_the_limited_rates() {
    let cfg = common::demo_cfg();
    let mut opts = LiveOptions::from_config(&cfg, OFFSET_NS).unwrap();
    opts.listen = "127.0.0.1:0".parse().unwrap();
    opts.max_rate_hz = RATE_HZ;
    opts.max_can_frames_per_s = CAN_FPS;
    opts.client_backlog_messages = 64;
    let server = LiveServer::start(opts).unwrap();
    let addr = server.local_addr();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let sink = server.sink();
    let (got, offered, worst, clients_seen) = rt.block_on(async {
        let (mut ws, info, chans) = connect(addr, None).await;
        assert_eq!(info["name"], "excavator-nmpc gateway");
        // Every channel of the log, with the log's schema; the 3D scene in protobuf.
        let bus = &cfg.transport.interface;
        for (topic, name) in [
            ("/state", schema::names::STATE),
            ("/reference", schema::names::REFERENCE),
            ("/command", schema::names::COMMAND),
            ("/nmpc", schema::names::NMPC),
            ("/safety", schema::names::SAFETY),
            ("/task", schema::names::TASK),
            ("/udp/link", schema::names::LINK),
            (&format!("/can/{bus}/rx"), schema::names::CAN_FRAME),
            (&format!("/can/{bus}/tx"), schema::names::CAN_FRAME),
            (&format!("/can/{bus}/events"), schema::names::BUS_EVENT),
        ] {
            let c = chans
                .iter()
                .find(|c| c.topic == topic)
                .unwrap_or_else(|| panic!("{topic} not advertised: {chans:?}"));
            assert_eq!(
                (c.encoding.as_str(), c.schema_encoding.as_str()),
                ("json", "jsonschema"),
                "{topic}"
            );
            assert_eq!(c.schema_name, name, "{topic}");
            let advertised: Value = serde_json::from_str(&c.schema).unwrap();
            assert_eq!(advertised, schema::schema(name).unwrap(), "{topic}");
        }
        for (topic, name) in [
            ("/tf", "foxglove.FrameTransforms"),
            ("/scene", "foxglove.SceneUpdate"),
        ] {
            let c = chans.iter().find(|c| c.topic == topic).unwrap();
            assert_eq!(
                (c.encoding.as_str(), c.schema_name.as_str()),
                ("protobuf", name)
            );
        }
        let rx = format!("/can/{bus}/rx");
        let topics = [
            "/state",
            "/reference",
            "/command",
            "/nmpc",
            "/safety",
            "/task",
            rx.as_str(),
            "/tf",
            "/scene",
        ];
        let subs = subscribe(&mut ws, &chans, &topics).await;
        // The client that stops reading: subscribed to everything, 4 KiB receive buffer.
        let (mut stalled, _, chans2) = connect(addr, Some(4096)).await;
        let all: Vec<&str> = chans2.iter().map(|c| c.topic.as_str()).collect();
        subscribe(&mut stalled, &chans2, &all).await;
        // Subscriptions are handled asynchronously by the server.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let clients_seen = server.clients();
        let feeder = std::thread::spawn(move || feed(&sink, 1.0, 3.0));
        let got = read_for(&mut ws, &subs, Duration::from_secs_f64(4.3)).await;
        let (offered, worst) = feeder.join().unwrap();
        drop(stalled);
        (got, offered, worst, clients_seen)
    });
    let counters = server.finish();
    assert_eq!(clients_seen, 2, "both clients connected");
    let n = |t: &str| got.get(t).map_or(0, |g| g.times.len());

    // Per-tick channels: 50 Hz offered, RATE_HZ received (the bounds leave room for a feeder
    // or a server thread held back on a loaded machine; without the limit this is 50 Hz).
    assert!(offered["state"] >= 190, "{offered:?}");
    for t in ["/state", "/reference", "/command", "/nmpc"] {
        let g = got.get(t).unwrap_or_else(|| panic!("nothing on {t}"));
        let r = g.rate_hz();
        assert!(
            (0.6 * RATE_HZ..=1.3 * RATE_HZ).contains(&r),
            "{t}: {r:.2} Hz over {} messages, expected {RATE_HZ}",
            g.times.len()
        );
        // Each payload is what the log writes: valid against the channel's schema.
        let name = match t {
            "/state" => schema::names::STATE,
            "/reference" => schema::names::REFERENCE,
            "/command" => schema::names::COMMAND,
            _ => schema::names::NMPC,
        };
        let s = schema::schema(name).unwrap();
        for (m, t_msg) in g.json.iter().zip(&g.times) {
            schema::check(&s, m).unwrap_or_else(|e| panic!("{t}: {e}: {m}"));
            // The message time is the record's time plus the offset, as in the log.
            assert_eq!(*t_msg, m["t_ns"].as_u64().unwrap() + OFFSET_NS, "{t}");
        }
    }
    // The run request is an event: never thinned.
    let safety = &got["/safety"];
    assert_eq!(
        safety.json.len() as u64,
        offered["safety"],
        "every /safety record arrives: {:?}",
        safety.json
    );
    assert!(
        safety
            .json
            .iter()
            .any(|m| m["event"] == "mode_changed" && m["to"] == "run"),
        "{:?}",
        safety.json
    );
    // CAN frames: more offered than the limit, CAN_FPS received.
    let rx = format!("/can/{}/rx", cfg.transport.interface);
    let offered_fps = offered["can_rx"] as f64 / 4.0;
    assert!(offered_fps > 1.5 * f64::from(CAN_FPS), "{offered:?}");
    let r = got[&rx].rate_hz();
    assert!(
        (0.6 * f64::from(CAN_FPS)..=1.3 * f64::from(CAN_FPS)).contains(&r),
        "{rx}: {r:.1} frames/s"
    );
    let can_schema = schema::schema(schema::names::CAN_FRAME).unwrap();
    for m in &got[&rx].json {
        schema::check(&can_schema, m).unwrap();
    }
    // The 3D scene: transforms decode, and the chain puts the grapple pin where /state has it.
    let tf = &got["/tf"];
    let mut matched = 0;
    let states: BTreeMap<u64, &Value> = got["/state"]
        .times
        .iter()
        .copied()
        .zip(got["/state"].json.iter())
        .collect();
    for (t, raw) in tf.times.iter().zip(&tf.raw) {
        let m = foxglove::schemas::FrameTransforms::decode(raw.as_slice()).unwrap();
        assert_eq!(m.transforms.len(), 4);
        if m.transforms[1].child_frame_id != "boom" {
            continue; // the reference's chain
        }
        if let Some(s) = states.get(t) {
            let pin = pin_of(&m);
            for (i, p) in pin.iter().enumerate() {
                let want = s["grapple_pin_m"][i].as_f64().unwrap();
                assert!((p - want).abs() < 1e-3, "{pin:?} vs {}", s["grapple_pin_m"]);
            }
            matched += 1;
        }
    }
    assert!(matched >= 20, "{matched} /tf messages matched a /state");
    assert!(
        tf.raw
            .iter()
            .map(|r| foxglove::schemas::FrameTransforms::decode(r.as_slice()).unwrap())
            .any(|m| m.transforms[1].child_frame_id == "reference/boom"),
        "the reference's chain is served too"
    );
    let scene = &got["/scene"];
    assert!(
        (3..=6).contains(&scene.raw.len()),
        "/scene about once a second: {}",
        scene.raw.len()
    );
    let s = foxglove::schemas::SceneUpdate::decode(scene.raw[0].as_slice()).unwrap();
    let ids: Vec<&str> = s.entities.iter().map(|e| e.id.as_str()).collect();
    for want in ["boom", "arm", "grapple", "reference/boom"] {
        assert!(ids.contains(&want), "{ids:?}");
    }
    // The tick's side: never a full queue, never a slow hand-off, despite the stalled client.
    assert_eq!(counters.dropped_queue_full, 0, "{counters:?}");
    assert!(counters.thinned > 0, "{counters:?}");
    // A hand-off that waited for the stalled client would wait for as long as it stalls;
    // the bound leaves room for the scheduler of a shared two-core machine.
    assert!(
        worst < Duration::from_millis(50),
        "the slowest offer took {worst:?}"
    );
    assert!(n("/task") <= n("/state"));
}

/// The layout the README tells people to import plots fields that exist: every Plot path and
/// raw-message topic names a served channel and a property of its schema, and the 3D panel
/// follows the scene's root frame.
#[test]
fn the_foxglove_layout_names_served_channels_and_fields() {
    let text = std::fs::read_to_string(common::configs().join("foxglove-layout.json")).unwrap();
    let layout: Value = serde_json::from_str(&text).unwrap();
    let panels = layout["configById"].as_object().unwrap();
    let schema_of = |topic: &str| match topic {
        "/state" => schema::schema(schema::names::STATE),
        "/reference" => schema::schema(schema::names::REFERENCE),
        "/command" => schema::schema(schema::names::COMMAND),
        "/nmpc" => schema::schema(schema::names::NMPC),
        "/safety" => schema::schema(schema::names::SAFETY),
        "/task" => schema::schema(schema::names::TASK),
        _ => None,
    };
    let mut plotted = 0;
    for (id, p) in panels {
        if id.starts_with("Plot!") {
            for path in p["paths"].as_array().unwrap() {
                let v = path["value"].as_str().unwrap();
                let (topic, field) = v.split_once('.').unwrap();
                let field = field.split('[').next().unwrap();
                let s = schema_of(topic).unwrap_or_else(|| panic!("{id}: {topic} not served"));
                assert!(
                    s["properties"].get(field).is_some(),
                    "{id}: {v}: no field {field} in {topic}'s schema"
                );
                plotted += 1;
            }
        } else if id.starts_with("RawMessages!") {
            let t = p["topicPath"].as_str().unwrap();
            assert!(schema_of(t).is_some(), "{id}: {t} not served");
        } else if id.starts_with("3D!") {
            assert_eq!(p["followTf"], gateway_core::live::ROOT_FRAME);
            assert_eq!(
                p["topics"][gateway_core::live::SCENE_TOPIC]["visible"],
                true
            );
        }
    }
    // q and reference of each joint, and the commands.
    assert!(plotted >= 9, "{plotted} plot paths");
    let layout_text = layout["layout"].to_string();
    for id in panels.keys() {
        assert!(
            layout_text.contains(id.as_str()),
            "{id} is configured but not placed"
        );
    }
}

/// A taken port fails the start with an error that names the address and `live.listen`.
#[test]
fn a_taken_port_is_a_clear_error_at_start() {
    let cfg = common::demo_cfg();
    let mut o = LiveOptions::from_config(&cfg, 0).unwrap();
    o.listen = "127.0.0.1:0".parse().unwrap();
    let first = LiveServer::start(o.clone()).unwrap();
    o.listen = first.local_addr();
    let e = LiveServer::start(o).unwrap_err().to_string();
    assert!(
        e.contains("live.listen") && e.contains(&first.local_addr().to_string()),
        "{e}"
    );
}
