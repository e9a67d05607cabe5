//! The live view: a Foxglove WebSocket server (the `foxglove` crate) serving the MCAP log's
//! channels and JSON Schemas ([`crate::logging::topic`]) while the gateway runs, plus a 3D scene
//! of the machine: `/tf` (`foxglove.FrameTransforms`: machine → upper → boom → arm →
//! grapple from the estimate, and the same chain under `reference/` from the reference) and
//! `/scene` (`foxglove.SceneUpdate`: a box per link, sized from `[kinematics]`).
//!
//! # What the tick pays
//! [`LiveSink::offer`] is a `try_send` of the record (`Copy`, fixed size) into a preallocated
//! bounded queue: it never blocks and never allocates; a full queue drops the record and
//! counts it; the `live-view` thread takes the queue's contents every [`POLL_PERIOD`] rather
//! than sleeping in a receive, so a `try_send` never has to wake it (no syscall on the tick).
//! Everything else happens on that thread: thinning, JSON and protobuf
//! encoding (only for channels a client subscribed to), and handing the bytes to the server,
//! whose tasks run on a one-worker tokio runtime of their own (`live-ws`). The server keeps a
//! bounded queue per client (`client_backlog_messages`) and drops the oldest messages of a
//! client that does not read, so neither a slow nor a stalled client reaches back to the
//! tick.
//!
//! # Rate limit
//! Every client receives each per-tick channel (`/state`, `/reference`, `/command`, `/nmpc`)
//! and `/tf` at most `max_rate_hz`, and each CAN frame channel at most
//! `max_can_frames_per_s` (token buckets on the wall clock, so a faster-than-real-time
//! simulation is thinned too). Events (`/safety`, `/task`, `/udp/link`, bus events) are
//! never thinned: they are rare and each one matters.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TryRecvError, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use foxglove::schemas::{
    Color, CubePrimitive, FrameTransform, FrameTransforms, Pose, Quaternion, SceneEntity,
    SceneUpdate, Timestamp, Vector3,
};
use foxglove::{Channel, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};

use crate::config::GatewayConfig;
use crate::error::{ConfigError, GatewayError};
use crate::logging::{schema, topic, topic::Topic};
use crate::record::{Record, ReferenceRecord, StateRecord};

/// The 3D scene's topics.
pub const TF_TOPIC: &str = "/tf";
/// The link geometry (re-sent every [`SCENE_PERIOD`], so a client that joins late gets it).
pub const SCENE_TOPIC: &str = "/scene";
/// How often `/scene` is re-sent.
pub const SCENE_PERIOD: Duration = Duration::from_secs(1);
/// How often the live view's thread takes what the tick queued (the queue holds
/// `queue_records`, many periods' worth).
pub const POLL_PERIOD: Duration = Duration::from_millis(10);
/// The fixed frame of the 3D scene (docs/contracts.md's machine frame).
pub const ROOT_FRAME: &str = "machine";

/// What to serve where.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    /// TCP address of the server (port 0: any free port; [`LiveServer::local_addr`] says which).
    pub listen: SocketAddr,
    /// Per-tick channels and `/tf`, per client, at most this often (Hz).
    pub max_rate_hz: f64,
    /// Each CAN frame channel, per client, at most this many frames per second.
    pub max_can_frames_per_s: u32,
    /// Records queued between the tick and the live view's thread.
    pub queue_records: usize,
    /// Messages queued per client.
    pub client_backlog_messages: usize,
    /// Bus names by bus index, for `/can/<name>/…`.
    pub bus_names: Vec<String>,
    /// Added to every record's monotonic `t_ns` for the message time (UNIX ns), as in the log.
    pub unix_offset_ns: u64,
    /// The arm's geometry, for the 3D scene.
    pub kinematics: plant::KinematicsConfig,
    /// The server's name, shown by Foxglove.
    pub name: String,
}

impl LiveOptions {
    /// The options of `cfg`'s `[live]` table, its bus and its kinematics.
    ///
    /// # Errors
    /// [`ConfigError::Field`] naming `live.listen`.
    pub fn from_config(cfg: &GatewayConfig, unix_offset_ns: u64) -> Result<Self, ConfigError> {
        Ok(Self {
            listen: cfg.live.listen_addr()?,
            max_rate_hz: cfg.live.max_rate_hz,
            max_can_frames_per_s: cfg.live.max_can_frames_per_s,
            queue_records: cfg.live.queue_records as usize,
            client_backlog_messages: cfg.live.client_backlog_messages as usize,
            bus_names: vec![cfg.transport.interface.clone()],
            unix_offset_ns,
            kinematics: cfg.kinematics,
            name: "excavator-nmpc gateway".into(),
        })
    }
}

/// What the live view counted (shared with the thread; atomics, read at any time).
#[derive(Debug, Default)]
struct Shared {
    queue_full: AtomicU64,
    received: AtomicU64,
    published: AtomicU64,
    thinned: AtomicU64,
    no_subscriber: AtomicU64,
    stop: AtomicBool,
}

/// The counters of a live view.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveCounters {
    /// Records the queue would not take (dropped on the tick's side).
    pub dropped_queue_full: u64,
    /// Records the thread took from the queue.
    pub received: u64,
    /// Messages handed to the server (each goes to every subscribed client).
    pub published: u64,
    /// Messages not sent because of the rate limit.
    pub thinned: u64,
    /// Records not encoded because no client subscribed to their channel.
    pub no_subscriber: u64,
}

/// The producer handle: cheap to clone, usable from the real-time thread.
#[derive(Clone)]
pub struct LiveSink {
    tx: SyncSender<Record>,
    shared: Arc<Shared>,
}

impl core::fmt::Debug for LiveSink {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LiveSink")
            .field(
                "dropped_queue_full",
                &self.shared.queue_full.load(Ordering::Relaxed),
            )
            .finish()
    }
}

impl LiveSink {
    /// Queues a copy of `r` without blocking or allocating; `false` if the queue was full (or
    /// the view has stopped) and the record was dropped (counted).
    pub fn offer(&self, r: &Record) -> bool {
        match self.tx.try_send(*r) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.shared.queue_full.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Records dropped so far because the queue was full.
    #[must_use]
    pub fn dropped(&self) -> u64 {
        self.shared.queue_full.load(Ordering::Relaxed)
    }
}

/// The running live view: the server and the thread that feeds it.
pub struct LiveServer {
    sink: LiveSink,
    addr: SocketAddr,
    clients: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
}

impl core::fmt::Debug for LiveServer {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LiveServer")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

/// A token bucket on the wall clock.
#[derive(Debug, Clone, Copy)]
struct Bucket {
    rate_per_s: f64,
    capacity: f64,
    tokens: f64,
    at: Instant,
}

impl Bucket {
    fn new(rate_per_s: f64, capacity: f64, now: Instant) -> Self {
        Self {
            rate_per_s,
            capacity,
            tokens: capacity,
            at: now,
        }
    }

    fn take(&mut self, now: Instant) -> bool {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.at = now;
        self.tokens = (self.tokens + dt * self.rate_per_s).min(self.capacity);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// A rotation of `angle_rad` about z (`z == true`) or y, as a quaternion.
fn rot(angle_rad: f64, z: bool) -> Quaternion {
    let (s, c) = (angle_rad * 0.5).sin_cos();
    if z {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        }
    } else {
        Quaternion {
            x: 0.0,
            y: s,
            z: 0.0,
            w: c,
        }
    }
}

fn v3(x: f64, y: f64, z: f64) -> Vector3 {
    Vector3 { x, y, z }
}

fn stamp(unix_ns: u64) -> Timestamp {
    Timestamp::new(
        u32::try_from(unix_ns / 1_000_000_000).unwrap_or(u32::MAX),
        (unix_ns % 1_000_000_000) as u32,
    )
}

/// The frames of the arm at joint angles `q = [swing, boom, arm]` (rad), each relative to its
/// parent, under `prefix` (`""` or `"reference/"`): `machine → {prefix}upper` (swing about z),
/// `→ {prefix}boom` (at the foot pin, boom chord along x: θ1 up is a rotation of −θ1 about y),
/// `→ {prefix}arm` (at the arm pin), `→ {prefix}grapple` (at the grapple pin, hanging: level
/// again in the upper structure).
#[must_use]
pub fn arm_transforms(
    k: &plant::KinematicsConfig,
    q: [f64; 3],
    prefix: &str,
    unix_ns: u64,
) -> FrameTransforms {
    let t = Some(stamp(unix_ns));
    let f = |parent: String, child: &str, tr: Vector3, r: Quaternion| FrameTransform {
        timestamp: t,
        parent_frame_id: parent,
        child_frame_id: format!("{prefix}{child}"),
        translation: Some(tr),
        rotation: Some(r),
    };
    FrameTransforms {
        transforms: vec![
            f(
                ROOT_FRAME.into(),
                "upper",
                v3(0.0, 0.0, 0.0),
                rot(q[0], true),
            ),
            f(
                format!("{prefix}upper"),
                "boom",
                v3(k.boom_foot_x_m, 0.0, k.boom_foot_z_m),
                rot(-q[1], false),
            ),
            f(
                format!("{prefix}boom"),
                "arm",
                v3(k.boom_length_m, 0.0, 0.0),
                rot(-q[2], false),
            ),
            f(
                format!("{prefix}arm"),
                "grapple",
                v3(k.arm_length_m, 0.0, 0.0),
                rot(q[1] + q[2], false),
            ),
        ],
    }
}

/// The link geometry: boxes for the undercarriage, the upper structure, boom, arm and
/// grapple on the estimate's frames, and translucent ones for the reference's.
#[must_use]
pub fn scene(k: &plant::KinematicsConfig, unix_ns: u64) -> SceneUpdate {
    let solid = Color {
        r: 0.95,
        g: 0.7,
        b: 0.1,
        a: 1.0,
    };
    let dark = Color {
        r: 0.25,
        g: 0.25,
        b: 0.28,
        a: 1.0,
    };
    let ghost = Color {
        r: 0.2,
        g: 0.6,
        b: 1.0,
        a: 0.35,
    };
    let cube = |center: Vector3, size: Vector3, color: Color| CubePrimitive {
        pose: Some(Pose {
            position: Some(center),
            orientation: Some(rot(0.0, true)),
        }),
        size: Some(size),
        color: Some(color),
    };
    let entity = |id: &str, frame: String, cubes: Vec<CubePrimitive>| SceneEntity {
        timestamp: Some(stamp(unix_ns)),
        frame_id: frame,
        id: id.into(),
        frame_locked: true,
        cubes,
        ..SceneEntity::default()
    };
    let links = |prefix: &str, color: Color| {
        vec![
            entity(
                &format!("{prefix}boom"),
                format!("{prefix}boom"),
                vec![cube(
                    v3(k.boom_length_m * 0.5, 0.0, 0.0),
                    v3(k.boom_length_m, 0.45, 0.6),
                    color,
                )],
            ),
            entity(
                &format!("{prefix}arm"),
                format!("{prefix}arm"),
                vec![cube(
                    v3(k.arm_length_m * 0.5, 0.0, 0.0),
                    v3(k.arm_length_m, 0.35, 0.45),
                    color,
                )],
            ),
            entity(
                &format!("{prefix}grapple"),
                format!("{prefix}grapple"),
                vec![cube(
                    v3(0.0, 0.0, -k.tool_offset_m * 0.5),
                    v3(0.9, 0.9, k.tool_offset_m.max(0.1)),
                    color,
                )],
            ),
        ]
    };
    let mut entities = vec![
        entity(
            "undercarriage",
            ROOT_FRAME.into(),
            vec![cube(v3(0.0, 0.0, 0.5), v3(4.5, 3.0, 1.0), dark)],
        ),
        entity(
            "upper",
            "upper".into(),
            vec![cube(v3(-0.8, 0.0, 1.6), v3(4.0, 2.8, 1.2), solid)],
        ),
    ];
    entities.extend(links("", solid));
    entities.extend(links("reference/", ghost));
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

/// The live view's thread state.
struct Publisher {
    channels: BTreeMap<Topic, Arc<RawChannel>>,
    buckets: BTreeMap<Topic, Bucket>,
    tf: Channel<FrameTransforms>,
    scene: Channel<SceneUpdate>,
    scene_sent: Option<Instant>,
    buses: Vec<String>,
    offset_ns: u64,
    kinematics: plant::KinematicsConfig,
    buf: String,
    shared: Arc<Shared>,
}

impl Publisher {
    fn new(ctx: &Arc<Context>, o: &LiveOptions, shared: Arc<Shared>) -> Result<Self, String> {
        let now = Instant::now();
        let mut channels = BTreeMap::new();
        let mut buckets = BTreeMap::new();
        let tick = Bucket::new(o.max_rate_hz, 2.0, now);
        let can_rate = f64::from(o.max_can_frames_per_s);
        let can = Bucket::new(can_rate, (can_rate * 0.1).max(16.0), now);
        for t in Topic::all(o.bus_names.len()) {
            let Some(name) = t.name(&o.bus_names) else {
                continue;
            };
            if t.is_can_frames() && o.max_can_frames_per_s == 0 {
                continue;
            }
            let text = schema::schema(t.schema_name()).map_or_else(String::new, |v| v.to_string());
            let ch = ctx
                .channel_builder(name.clone())
                .message_encoding("json")
                .schema(Schema::new(
                    t.schema_name(),
                    "jsonschema",
                    text.into_bytes(),
                ))
                .build_raw()
                .map_err(|e| format!("channel {name}: {e}"))?;
            channels.insert(t, ch);
            if t.is_per_tick() {
                buckets.insert(t, tick);
            } else if t.is_can_frames() {
                buckets.insert(t, can);
            }
        }
        Ok(Self {
            channels,
            buckets,
            tf: ctx.channel_builder(TF_TOPIC).build(),
            scene: ctx.channel_builder(SCENE_TOPIC).build(),
            scene_sent: None,
            buses: o.bus_names.clone(),
            offset_ns: o.unix_offset_ns,
            kinematics: o.kinematics,
            buf: String::with_capacity(4096),
            shared,
        })
    }

    fn count(c: &AtomicU64) {
        c.fetch_add(1, Ordering::Relaxed);
    }

    fn handle(&mut self, r: &Record, now: Instant) {
        Self::count(&self.shared.received);
        let unix_ns = self.offset_ns.saturating_add(r.t_ns());
        let t = Topic::of(r);
        let json = self.channels.get(&t).filter(|c| c.has_sinks()).cloned();
        // `/state` and `/reference` also drive `/tf`: one rate decision for the record, so a
        // transform and the state it came from go out together.
        let tf = matches!(r, Record::State(_) | Record::Reference(_)) && self.tf.has_sinks();
        if json.is_none() && !tf {
            Self::count(&self.shared.no_subscriber);
            return;
        }
        if let Some(b) = self.buckets.get_mut(&t)
            && !b.take(now)
        {
            Self::count(&self.shared.thinned);
            return;
        }
        if tf {
            match r {
                Record::State(s) => self.tf_state(s, unix_ns),
                Record::Reference(s) => self.tf_reference(s, unix_ns),
                _ => {}
            }
        }
        let Some(ch) = json else {
            return;
        };
        let bus = t
            .bus()
            .and_then(|b| self.buses.get(usize::from(b)))
            .map_or("unknown", String::as_str);
        topic::encode(&mut self.buf, r, bus);
        ch.log_with_meta(self.buf.as_bytes(), PartialMetadata::with_log_time(unix_ns));
        Self::count(&self.shared.published);
    }

    fn tf_state(&self, s: &StateRecord, unix_ns: u64) {
        // Before the estimator has its windows the angles mean nothing: no transforms.
        if !s.valid.iter().all(|v| *v) {
            return;
        }
        let q = [s.x[0], s.x[1], s.x[2]];
        let msg = arm_transforms(&self.kinematics, q, "", unix_ns);
        self.tf.log_with_time(&msg, unix_ns);
        Self::count(&self.shared.published);
    }

    fn tf_reference(&self, r: &ReferenceRecord, unix_ns: u64) {
        if !r.r_y.iter().all(|v| v.is_finite()) {
            return;
        }
        let msg = arm_transforms(&self.kinematics, r.r_y, "reference/", unix_ns);
        self.tf.log_with_time(&msg, unix_ns);
        Self::count(&self.shared.published);
    }

    /// Re-sends `/scene` every [`SCENE_PERIOD`] while someone subscribes.
    fn periodic(&mut self, now: Instant) {
        if !self.scene.has_sinks() {
            self.scene_sent = None;
            return;
        }
        if self
            .scene_sent
            .is_some_and(|t| now.saturating_duration_since(t) < SCENE_PERIOD)
        {
            return;
        }
        self.scene_sent = Some(now);
        let unix_ns = crate::clock::unix_now_ns();
        self.scene
            .log_with_time(&scene(&self.kinematics, unix_ns), unix_ns);
        Self::count(&self.shared.published);
    }
}

impl LiveServer {
    /// Binds the server and starts the thread. Fails here (before the loop starts) when the
    /// address cannot be bound.
    ///
    /// # Errors
    /// [`GatewayError::Io`] naming the address (`live.listen`).
    pub fn start(opts: LiveOptions) -> Result<Self, GatewayError> {
        let shared = Arc::new(Shared::default());
        let (tx, rx) = mpsc::sync_channel::<Record>(opts.queue_records.max(1));
        let (ready_tx, ready_rx) = mpsc::sync_channel::<Result<SocketAddr, String>>(1);
        let clients = Arc::new(AtomicU64::new(0));
        let shared2 = shared.clone();
        let clients2 = clients.clone();
        let listen = opts.listen;
        let thread = std::thread::Builder::new()
            .name("live-view".into())
            .spawn(move || serve(&opts, &rx, &ready_tx, &shared2, &clients2))
            .map_err(|e| crate::error::context("live view thread", e))?;
        let addr = match ready_rx.recv() {
            Ok(Ok(a)) => a,
            Ok(Err(m)) => {
                let _ = thread.join();
                return Err(GatewayError::Io(std::io::Error::other(format!(
                    "live view on {listen} (live.listen): {m}"
                ))));
            }
            Err(_) => {
                let _ = thread.join();
                return Err(GatewayError::Io(std::io::Error::other(format!(
                    "live view on {listen} (live.listen): the server thread ended at start"
                ))));
            }
        };
        tracing::info!(url = %format!("ws://{addr}"), "live view (Foxglove WebSocket)");
        Ok(Self {
            sink: LiveSink { tx, shared },
            addr,
            clients,
            thread: Some(thread),
        })
    }

    /// A producer handle.
    #[must_use]
    pub fn sink(&self) -> LiveSink {
        self.sink.clone()
    }

    /// The address the server listens on.
    #[must_use]
    pub const fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Clients connected (as of the thread's last look, at most 100 ms old).
    #[must_use]
    pub fn clients(&self) -> u64 {
        self.clients.load(Ordering::Relaxed)
    }

    /// What the view counted so far.
    #[must_use]
    pub fn counters(&self) -> LiveCounters {
        let s = &self.sink.shared;
        LiveCounters {
            dropped_queue_full: s.queue_full.load(Ordering::Relaxed),
            received: s.received.load(Ordering::Relaxed),
            published: s.published.load(Ordering::Relaxed),
            thinned: s.thinned.load(Ordering::Relaxed),
            no_subscriber: s.no_subscriber.load(Ordering::Relaxed),
        }
    }

    /// Stops the server (clients are disconnected) and the thread; returns the counters.
    #[must_use]
    pub fn finish(mut self) -> LiveCounters {
        self.stop();
        self.counters()
    }

    fn stop(&mut self) {
        self.sink.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The `live-view` thread: the server's runtime, the server, then the publishing loop.
fn serve(
    o: &LiveOptions,
    rx: &Receiver<Record>,
    ready: &SyncSender<Result<SocketAddr, String>>,
    shared: &Arc<Shared>,
    clients: &Arc<AtomicU64>,
) {
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("live-ws")
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            let _ = ready.send(Err(format!("tokio runtime: {e}")));
            return;
        }
    };
    let ctx = Context::new();
    let publisher = match Publisher::new(&ctx, o, shared.clone()) {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let server = WebSocketServer::new()
        .context(&ctx)
        .name(o.name.clone())
        .bind(o.listen.ip().to_string(), o.listen.port())
        .message_backlog_size(o.client_backlog_messages.max(1))
        .tokio_runtime(runtime.handle());
    let handle = match runtime.block_on(server.start()) {
        Ok(h) => h,
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return;
        }
    };
    let addr = SocketAddr::new(o.listen.ip(), handle.port());
    let _ = ready.send(Ok(addr));
    // The client count, for the caller's status line, refreshed by the loop below.
    let watch = {
        let clients = clients.clone();
        let h = &handle;
        move || clients.store(h.client_count() as u64, Ordering::Relaxed)
    };
    let mut p = publisher;
    let mut last_watch = Instant::now();
    'serve: loop {
        if shared.stop.load(Ordering::Acquire) {
            break;
        }
        // Polled, not a blocking receive: a receiver asleep in `recv` would make every
        // `try_send` on the tick a futex wake-up (a syscall and a context switch per record).
        std::thread::sleep(POLL_PERIOD);
        loop {
            match rx.try_recv() {
                Ok(r) => p.handle(&r, Instant::now()),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => break 'serve,
            }
        }
        let now = Instant::now();
        p.periodic(now);
        if now.saturating_duration_since(last_watch) >= Duration::from_millis(100) {
            last_watch = now;
            watch();
        }
    }
    runtime.block_on(handle.stop().wait());
    clients.store(0, Ordering::Relaxed);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> plant::KinematicsConfig {
        plant::KinematicsConfig {
            boom_foot_x_m: 0.15,
            boom_foot_z_m: 1.9,
            boom_length_m: 5.7,
            arm_length_m: 2.9,
            tool_offset_m: 1.45,
        }
    }

    /// Rotates `v` by the unit quaternion `q`.
    fn apply(q: &Quaternion, v: [f64; 3]) -> [f64; 3] {
        let (qx, qy, qz, w) = (q.x, q.y, q.z, q.w);
        // t = 2 q_vec × v; v' = v + w t + q_vec × t
        let t = [
            2.0 * (qy * v[2] - qz * v[1]),
            2.0 * (qz * v[0] - qx * v[2]),
            2.0 * (qx * v[1] - qy * v[0]),
        ];
        [
            v[0] + w * t[0] + (qy * t[2] - qz * t[1]),
            v[1] + w * t[1] + (qz * t[0] - qx * t[2]),
            v[2] + w * t[2] + (qx * t[1] - qy * t[0]),
        ]
    }

    /// Where the origin and the z axis of the chain's last frame are in the machine frame.
    fn compose(tfs: &FrameTransforms) -> ([f64; 3], [f64; 3]) {
        let mut p = [0.0; 3];
        let mut z = [0.0, 0.0, 1.0];
        for tf in tfs.transforms.iter().rev() {
            let r = tf.rotation.unwrap();
            let t = tf.translation.unwrap();
            let q = apply(&r, p);
            p = [q[0] + t.x, q[1] + t.y, q[2] + t.z];
            z = apply(&r, z);
        }
        (p, z)
    }

    #[test]
    fn the_frames_put_the_grapple_where_the_kinematics_do() {
        let k = k();
        for q in [
            [0.0, 0.0, -std::f64::consts::FRAC_PI_2],
            [0.7, 0.4, -1.9],
            [-2.5, -0.2, -0.6],
        ] {
            let tfs = arm_transforms(&k, q, "", 0);
            let (p, z) = compose(&tfs);
            let want = k.forward(q).grapple_pin;
            for i in 0..3 {
                assert!((p[i] - want[i]).abs() < 1e-9, "q {q:?}: {p:?} vs {want:?}");
            }
            // The grapple hangs: its z axis is the machine's.
            assert!((z[2] - 1.0).abs() < 1e-9, "q {q:?}: grapple z {z:?}");
            assert_eq!(tfs.transforms[0].parent_frame_id, ROOT_FRAME);
            assert_eq!(tfs.transforms[3].child_frame_id, "grapple");
        }
        let r = arm_transforms(&k, [0.0; 3], "reference/", 0);
        assert_eq!(r.transforms[0].parent_frame_id, ROOT_FRAME);
        assert_eq!(r.transforms[1].parent_frame_id, "reference/upper");
    }

    #[test]
    fn the_bucket_holds_the_rate() {
        let t0 = Instant::now();
        let mut b = Bucket::new(10.0, 2.0, t0);
        // 100 offers a millisecond apart (0.1 s): the burst of 2 plus one per 100 ms.
        let sent = (0..100)
            .filter(|i| b.take(t0 + Duration::from_millis(*i)))
            .count();
        assert_eq!(sent, 2);
        let sent = (0..1000)
            .filter(|i| b.take(t0 + Duration::from_millis(100 + i * 10)))
            .count();
        // 10 s at 100 offers/s: 10/s come through.
        assert!((99..=102).contains(&sent), "{sent}");
    }
}
