//! Latency of the gateway in real time on the in-process bus: the real-time shell
//! (`gateway_core::rt`) with the configured controller (the NMPC with the shipped model, or the PID
//! baseline when no model ships yet) running the scrap-handling task against the simulated
//! machine on another thread, for `--seconds` of wall time.
//!
//! ```text
//! cargo bench -p gateway-core --bench latency -- [--seconds 20] [--rt-priority 80] [--law config|pid|nmpc-random]
//!     [--live off|no-client|client|stalled]
//! ```
//!
//! `--live`: the live view ([`gateway_core::live`], the demo config's `[live]` rates) on a free
//! port: `no-client` serves nobody, `client` has one protocol client subscribed to every
//! channel and reading all of it, `stalled` one subscribed to every channel with a 4 KiB
//! receive buffer that never reads. Every line then carries `live` and the view's counters.
//!
//! `--law nmpc-random`: the NMPC at the configured dimensions (h, N, j, 30 GD iterations, 10
//! online loops) with seeded random weights, for its compute time inside the loop before a
//! model ships; it does not track the task (the supervisor may stop it; the JSON says when).
//!
//! One JSON line per result (µs):
//! - `tick_jitter_us`: timer wake-up minus the tick's scheduled instant.
//! - `frame_in_to_handled_us`: a sensor frame's send stamp (the in-process bus's stand-in for
//!   the kernel receive timestamp) to the end of the core's `handle_can` for it.
//! - `deadline_to_valve_out_us`: the tick's scheduled instant to its last valve/TSC1 frame
//!   handed to the bus (jitter + estimate + supervisor + controller + frames).
//! - `tick_to_valve_out_us`: timer wake-up to that frame (the work alone).
//! - `sensor_in_to_valve_out_us`: the path a sensor frame takes inside the gateway, bounded
//!   per quantile as `frame_in_to_handled + tick_to_valve_out` (the tick waits for the 20 ms
//!   grid in between by design; that wait is the sampling period, not gateway latency).
//!
//! Each line has `budget_us` and `ok` where DESIGN.md sets a budget (1000 µs p99).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use drivers::link::ModeRequest;
use gateway_core::clock::Clock;
use gateway_core::config::GatewayConfig;
use gateway_core::core::{Gateway, GatewayOptions};
use gateway_core::outputs::Outputs;
use gateway_core::rt::{self, Histogram, RtIo, RtStats};
use gateway_core::transport::{CanPort, Transport, channel};

fn arg<T: std::str::FromStr>(name: &str) -> Option<T> {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1))
        .and_then(|v| v.parse().ok())
}

fn line(metric: &str, h: &Histogram, budget_us: Option<f64>, extra: &str) {
    let p99 = h.percentile_us(0.99);
    let budget = budget_us.map_or(String::new(), |b| {
        format!(",\"budget_us\":{b},\"ok\":{}", p99 <= b)
    });
    println!(
        "{{\"bench\":\"gateway_latency\",\"metric\":\"{metric}\",\"n\":{},\"p50\":{},\"p99\":{},\"p999\":{},\"max\":{:.1},\"mean\":{:.1}{budget}{extra}}}",
        h.count(),
        h.percentile_us(0.5),
        p99,
        h.percentile_us(0.999),
        h.max_us(),
        h.mean_us()
    );
}

/// The bench's Foxglove WebSocket client (the protocol test's, in short): subscribes to every
/// channel, then reads everything (`read`) or nothing ever again. Returns the messages read.
fn live_client(addr: std::net::SocketAddr, read: bool, stop: Arc<AtomicBool>) -> u64 {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        if !read {
            sock.set_recv_buffer_size(4096).unwrap();
        }
        let tcp = sock.connect(addr).await.unwrap();
        let mut req = format!("ws://{addr}").into_client_request().unwrap();
        req.headers_mut()
            .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
        let (mut ws, _) = tokio_tungstenite::client_async(req, tcp).await.unwrap();
        let mut subs = Vec::new();
        while subs.is_empty() {
            let Some(Ok(Message::Text(t))) = ws.next().await else {
                continue;
            };
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            if v["op"] == "advertise" {
                for (i, c) in v["channels"].as_array().unwrap().iter().enumerate() {
                    subs.push(serde_json::json!({"id": i + 1, "channelId": c["id"]}));
                }
            }
        }
        ws.send(Message::text(
            serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string(),
        ))
        .await
        .unwrap();
        let mut n = 0u64;
        while !stop.load(Ordering::Relaxed) {
            if read {
                match tokio::time::timeout(Duration::from_millis(100), ws.next()).await {
                    Ok(Some(Ok(Message::Binary(_)))) => n += 1,
                    Ok(None | Some(Err(_))) => break,
                    _ => {}
                }
            } else {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
        n
    })
}

fn main() {
    let seconds: f64 = arg("--seconds").unwrap_or(20.0);
    let live_mode: String = arg("--live").unwrap_or_else(|| "off".into());
    let live = match live_mode.as_str() {
        "off" => None,
        "no-client" | "client" | "stalled" => {
            let mut o = gateway_core::live::LiveOptions::from_config(
                &GatewayConfig::embedded_demo(
                    &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs"),
                )
                .expect("embedded demo config"),
                0,
            )
            .expect("[live]");
            o.listen = "127.0.0.1:0".parse().unwrap();
            Some(gateway_core::live::LiveServer::start(o).expect("live view"))
        }
        other => panic!("--live {other}: one of off, no-client, client, stalled"),
    };
    let client_stop = Arc::new(AtomicBool::new(false));
    let client = live.as_ref().and_then(|l| {
        let read = match live_mode.as_str() {
            "client" => true,
            "stalled" => false,
            _ => return None,
        };
        let addr = l.local_addr();
        let stop = client_stop.clone();
        Some(std::thread::spawn(move || live_client(addr, read, stop)))
    });
    let live_sink = live.as_ref().map(gateway_core::live::LiveServer::sink);
    let rt_priority: Option<i32> = arg("--rt-priority");
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut cfg = GatewayConfig::embedded_demo(&configs).expect("embedded demo config");
    cfg.link.enabled = false;
    cfg.logging.enabled = false;
    let law_arg: String = arg("--law").unwrap_or_else(|| "config".into());
    let (law, law_name, fallback) = match law_arg.as_str() {
        "pid" => (
            gateway_core::control::ControlLaw::Pid(
                gateway_core::control::ControlLaw::pid(&cfg).expect("pid"),
            ),
            "pid",
            None,
        ),
        "nmpc-random" => {
            let m = &cfg.controller.model;
            let meta = controller::model::ModelMeta::new(
                m.history_len,
                m.horizon,
                m.hidden,
                cfg.controller.period_ms,
            );
            let w = controller::model::SsmpWeights::random(meta, 2024);
            let nmpc =
                controller::nmpc::Nmpc::new(&cfg.controller, &w).expect("nmpc from random weights");
            let law = gateway_core::control::NmpcLaw::new(nmpc, m.horizon);
            (
                gateway_core::control::ControlLaw::Nmpc(Box::new(law)),
                "nmpc-random",
                None,
            )
        }
        _ => gateway_core::control::law_with_fallback(&cfg).expect("control law"),
    };
    let task = gateway_core::task::TaskFile::load(
        &cfg.resolve_path(cfg.task.file.as_ref().expect("demo task")),
    )
    .expect("task file");
    let tables = gateway_core::sim::sim_tables(&cfg).expect("[plant]");
    let period_ns = cfg.period_ns();

    let stop = Arc::new(AtomicBool::new(false));
    let (port, peer) = channel::pair(1024);
    let machine = channel::spawn_simulated_machine(
        &tables,
        peer,
        stop.clone(),
        Duration::from_micros(500),
        false,
        // The machine's ECUs do not wait for a busy computer: its thread runs just below
        // the loop's priority when the loop is real time.
        rt_priority.map(|p| (p - 1).max(1)),
    )
    .expect("simulated machine");

    let loop_thread = std::thread::Builder::new()
        .name("gw-loop".into())
        .spawn(move || {
            let sched = match rt_priority.map(gateway_core::clock::set_realtime_priority) {
                Some(Ok(())) => "sched_fifo",
                Some(Err(e)) => {
                    eprintln!("{e}");
                    "other (SCHED_FIFO refused)"
                }
                None => "other",
            };
            let mut gw = Gateway::new(&cfg, law, Clock::monotonic(), GatewayOptions::default())
                .expect("gateway");
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            let stats = runtime.block_on(async {
                let mut io = RtIo {
                    transport: Transport::from_port(CanPort::Channel(port), "sim0"),
                    link: None,
                    log: None,
                    live: live_sink,
                    state: None,
                    journal: None,
                };
                let mut out = Outputs::new(4096);
                let mut stats = RtStats::default();
                // One second at rest (estimator windows, controller history), then the task.
                let warm = tokio::time::sleep(Duration::from_secs(1));
                rt::run(&mut gw, period_ns, &mut io, &mut out, &mut stats, warm)
                    .await
                    .unwrap();
                gw.set_goal(0, task.goal);
                let now = gw.clock().now_ns();
                gw.request_mode(now, ModeRequest::Run);
                let mut stats = RtStats::default();
                let run = tokio::time::sleep(Duration::from_secs_f64(seconds));
                rt::run(&mut gw, period_ns, &mut io, &mut out, &mut stats, run)
                    .await
                    .unwrap();
                stats
            });
            (stats, sched, *gw.counters(), gw.mode(), gw.faults().bits())
        })
        .unwrap();
    let (stats, sched, counters, mode, faults) = loop_thread.join().unwrap();
    stop.store(true, Ordering::Relaxed);
    let m = machine.join().unwrap();
    let live_clients = live
        .as_ref()
        .map_or(0, gateway_core::live::LiveServer::clients);
    client_stop.store(true, Ordering::Relaxed);
    let client_read = client.map(|c| c.join().unwrap());
    let live_counters = live.map(gateway_core::live::LiveServer::finish);

    let live_json = live_counters.map_or(String::new(), |c| {
        format!(
            ",\"live_clients\":{live_clients},\"live_client_read\":{},\"live_published\":{},\"live_thinned\":{},\"live_dropped_queue_full\":{},\"live_tick_dropped\":{}",
            client_read.map_or("null".into(), |n| n.to_string()),
            c.published,
            c.thinned,
            c.dropped_queue_full,
            stats.live_dropped
        )
    });
    let common = format!(
        ",\"law\":\"{law_name}\",\"law_fallback\":{},\"sched\":\"{sched}\",\"seconds\":{seconds},\"cpus\":{},\"live\":\"{live_mode}\"{live_json}",
        fallback.map_or("null".into(), |f| format!("{f:?}")),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    line("tick_jitter_us", &stats.jitter, Some(1000.0), &common);
    line(
        "frame_in_to_handled_us",
        &stats.rx_to_handled,
        None,
        &common,
    );
    line(
        "deadline_to_valve_out_us",
        &stats.deadline_to_tx,
        None,
        &common,
    );
    line("tick_to_valve_out_us", &stats.tick_to_tx, None, &common);
    let bound = |p: f64| stats.rx_to_handled.percentile_us(p) + stats.tick_to_tx.percentile_us(p);
    println!(
        "{{\"bench\":\"gateway_latency\",\"metric\":\"sensor_in_to_valve_out_us\",\"p50\":{},\"p99\":{},\"budget_us\":1000,\"ok\":{},\"kind\":\"bound: frame_in_to_handled + tick_to_valve_out per quantile\"{common}}}",
        bound(0.5),
        bound(0.99),
        bound(0.99) <= 1000.0
    );
    println!(
        "{{\"bench\":\"gateway_latency\",\"metric\":\"run\",\"ticks\":{},\"missed_ticks\":{},\"controller_steps\":{},\"controller_failures\":{},\"tick_compute_us_max\":{},\"mode_at_end\":\"{}\",\"faults\":{faults},\"machine_frames_sent\":{},\"machine_send_dropped\":{},\"tx_dropped\":{}{common}}}",
        stats.ticks,
        stats.missed_ticks,
        counters.controller_steps,
        counters.controller_failures,
        counters.tick_compute_ns_max / 1000,
        mode.name(),
        m.sent,
        m.send_dropped,
        stats.tx_dropped
    );
}
