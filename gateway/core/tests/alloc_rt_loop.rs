//! The real-time loop as a whole allocates nothing once running: two seconds of real time of
//! `rt::run` (timerfd ticks, frames in from the simulated machine on the channel bus, the
//! core's tick with the PID baseline tracking a goal, frames out, records into the MCAP
//! queue and the live view's queue), counted on the loop's thread only (the machine thread,
//! the MCAP writer thread and the live view's threads allocate freely; they are not the hot
//! path).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use drivers::link::{Goal, ModeRequest};
use gateway_core::clock::Clock;
use gateway_core::config::{Compression, GatewayConfig};
use gateway_core::control::ControlLaw;
use gateway_core::core::{Gateway, GatewayOptions};
use gateway_core::logging::{LogOptions, LogWriter};
use gateway_core::outputs::Outputs;
use gateway_core::rt::{self, RtIo, RtStats};
use gateway_core::safety::{Fault, FaultSet};
use gateway_core::transport::{CanPort, Transport, channel};

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

#[test]
fn two_seconds_of_the_running_loop_allocate_nothing() {
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut cfg = GatewayConfig::embedded_demo(&configs).unwrap();
    cfg.link.enabled = false;
    let law = ControlLaw::Pid(ControlLaw::pid(&cfg).unwrap());
    let mut gw = Gateway::new(&cfg, law, Clock::monotonic(), GatewayOptions::default()).unwrap();
    let tables = gateway_core::sim::sim_tables(&cfg).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (port, peer) = channel::pair(1024);
    let machine = channel::spawn_simulated_machine(
        &tables,
        peer,
        stop.clone(),
        Duration::from_micros(500),
        false,
        None,
    )
    .unwrap();
    let path = std::env::temp_dir().join(format!("gw-alloc-loop-{}.mcap", std::process::id()));
    let state_path =
        std::env::temp_dir().join(format!("gw-alloc-loop-{}-state.json", std::process::id()));
    let writer = LogWriter::create(LogOptions {
        path: path.clone(),
        compression: Compression::Zstd,
        chunk_period_ms: 200,
        queue_records: 65_536,
        bus_names: vec!["sim0".into()],
        unix_offset_ns: 0,
        metadata: vec![],
    })
    .unwrap();
    let mut live_opts = gateway_core::live::LiveOptions::from_config(&cfg, 0).unwrap();
    live_opts.listen = "127.0.0.1:0".parse().unwrap();
    let live = gateway_core::live::LiveServer::start(live_opts).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (allocs, stats) = rt.block_on(async {
        let mut io = RtIo {
            transport: Transport::from_port(CanPort::Channel(port), "sim0"),
            link: None,
            log: Some(writer.sink()),
            live: Some(live.sink()),
            // The safety state file's writer: the loop checks it every iteration.
            state: Some(
                gateway_core::persist::StatePersister::start(&state_path, FaultSet::EMPTY).unwrap(),
            ),
            // The stderr journal: a `try_send` per `/safety` record.
            journal: Some(
                gateway_core::journal::Journal::start("gateway run --reset".into())
                    .unwrap()
                    .0,
            ),
        };
        let mut out = Outputs::new(4096);
        let mut stats = RtStats::default();
        // Warm-up: estimator windows fill, the goal starts, every buffer has been touched.
        rt::run(
            &mut gw,
            cfg.period_ns(),
            &mut io,
            &mut out,
            &mut stats,
            tokio::time::sleep(Duration::from_secs(1)),
        )
        .await
        .unwrap();
        let q0 = cfg.machine.start_pose_rad();
        gw.set_goal(
            0,
            Goal::Joints {
                goal_id: 3,
                q_rad: [(q0[0] + 0.3) as f32, q0[1] as f32, q0[2] as f32],
            },
        );
        let now = gw.clock().now_ns();
        gw.request_mode(now, ModeRequest::Run);
        rt::run(
            &mut gw,
            cfg.period_ns(),
            &mut io,
            &mut out,
            &mut stats,
            tokio::time::sleep(Duration::from_millis(500)),
        )
        .await
        .unwrap();
        // Counted: the whole loop for two seconds (the timer of the shutdown future is made
        // before arming).
        let mut stats = RtStats::default();
        let end = tokio::time::sleep(Duration::from_secs(2));
        let shutdown = async {
            testkit::arm();
            end.await;
            testkit::disarm();
        };
        testkit::reset_thread();
        let exit = rt::run(
            &mut gw,
            cfg.period_ns(),
            &mut io,
            &mut out,
            &mut stats,
            shutdown,
        )
        .await
        .unwrap();
        testkit::disarm();
        assert_eq!(exit, rt::Exit::Shutdown);
        let allocs = testkit::thread_allocations();
        // Handing a changed latched set to the state writer allocates nothing either.
        let st = io.state.take().unwrap();
        assert!(!st.failed());
        let mut f = FaultSet::EMPTY;
        f.insert(Fault::LinkLoss);
        let ((), n) = testkit::counted(|| {
            st.update(f);
            st.update(FaultSet::EMPTY);
        });
        assert_eq!(n, 0, "StatePersister::update allocated");
        st.finish(FaultSet::EMPTY, true).unwrap();
        (allocs, stats)
    });
    let _ = std::fs::remove_file(&state_path);
    stop.store(true, Ordering::Relaxed);
    let _ = machine.join();
    let log = writer.finish(vec![]).unwrap();
    let live = live.finish();
    assert!(live.received > 1000, "{live:?}");
    let _ = std::fs::remove_file(&path);
    assert!(stats.ticks >= 95, "{} ticks", stats.ticks);
    assert_eq!(
        gw.mode(),
        gateway_core::record::Mode::Run,
        "faults {:?}",
        gw.faults()
    );
    assert!(gw.counters().controller_steps >= 120);
    assert!(log.total_messages() > 1000);
    assert_eq!(
        allocs, 0,
        "{allocs} allocations on the loop thread in {} ticks",
        stats.ticks
    );
}
