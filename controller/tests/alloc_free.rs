//! No heap allocation per tick after construction: a counting global allocator around 1000
//! ticks of the NMPC (prepare, solve, learn) in every mode, and of the PID.

use controller::config::{
    BatchSelection, ControllerConfig, Gear, GearConfig, GearSearch, OutputRule, PidConfig,
    SimdChoice,
};
use controller::model::{ModelMeta, SsmpWeights};
use controller::nmpc::{Nmpc, Reference, TickInput};
use controller::pid::Pid;
use controller::rng::SplitMix64;

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

fn run(
    c: &mut Nmpc,
    ticks: usize,
    start: usize,
    rng: &mut SplitMix64,
    r_pos: &[f32],
    r_vel: &[f32],
) -> usize {
    for k in start..start + ticks {
        let t = k as f32 * 0.02;
        let state = core::array::from_fn(|i| 0.3 * (t * (1.0 + i as f32 * 0.1)).sin());
        let applied = [
            rng.symmetric(0.5),
            rng.symmetric(0.5),
            rng.symmetric(0.5),
            1450.0,
        ];
        let input = TickInput {
            now_ns: k as u64 * 20_000_000,
            state,
            applied,
            reference: Reference {
                position_rad: r_pos,
                velocity_rad_s: r_vel,
            },
        };
        if c.prepare(&input).is_ok() {
            let sol = *c.solve().expect("solve");
            assert!(sol.command.valves.iter().all(|v| v.is_finite()));
            c.learn();
        }
        if k % 400 == 399 {
            c.start_task();
        }
    }
    start + ticks
}

#[test]
fn thousand_ticks_allocate_nothing() {
    // The third variant runs the sparse W1 update of random batches (off by default, see
    // `controller::online`) on the portable kernels, which every machine has.
    let variants = [
        (
            BatchSelection::Latest,
            GearSearch::AfterGd,
            false,
            OutputRule::Mean,
            SimdChoice::Auto,
        ),
        (
            BatchSelection::Random,
            GearSearch::PerGear,
            true,
            OutputRule::First,
            SimdChoice::Auto,
        ),
        (
            BatchSelection::Random,
            GearSearch::AfterGd,
            false,
            OutputRule::Mean,
            SimdChoice::Portable,
        ),
    ];
    for (sel, search, warm, output, simd) in variants {
        let (h, n, j) = (20, 10, 128);
        let mut cfg = ControllerConfig::for_dims(h, n, j);
        cfg.simd = simd;
        cfg.online.batch_selection = sel;
        cfg.nmpc.gear_search = search;
        cfg.nmpc.warm_start = warm;
        cfg.nmpc.output = output;
        // The second variant also runs the disturbance estimate (an extra H forward a tick).
        if warm {
            cfg.nmpc.disturbance_gain = [0.05; 3];
        }
        let w = SsmpWeights::random(ModelMeta::new(h, n, j, 20), 3);
        let mut c = Nmpc::new(&cfg, &w).unwrap();
        if simd == SimdChoice::Portable {
            // The padding skip and the sparse W1 update (off by default, see `online`).
            c.set_online_dense_reference(false);
            c.set_online_sparse_w1_update(true);
        }
        let r_pos: Vec<f32> = (0..3 * n).map(|i| [0.5, -0.2, 0.4][i % 3]).collect();
        let r_vel = vec![0.0f32; 3 * n];
        let mut rng = SplitMix64::new(1);
        // Warm-up: history, sample ring, first training and a task restart.
        let next = run(&mut c, 100, 0, &mut rng, &r_pos, &r_vel);
        // Counted on this thread: the harness's own thread allocates now and then meanwhile.
        let (_, allocations) =
            testkit::counted(|| run(&mut c, 1000, next, &mut rng, &r_pos, &r_vel));
        assert_eq!(
            allocations, 0,
            "{sel:?} {search:?} {simd:?}: {allocations} allocations in 1000 ticks"
        );
    }
    let pid_cfg = PidConfig {
        kp: [2.0; 3],
        ki: [0.5; 3],
        kd: [0.1; 3],
        dead_zone: [0.1; 3],
        dead_band_rad: [0.01; 3],
        integral_limit: [0.3; 3],
        gear: Gear::Low,
        valve_min: [-1.0; 3],
        valve_max: [1.0; 3],
    };
    let mut pid = Pid::from_parts(&pid_cfg, &GearConfig::default());
    let ((), allocations) = testkit::counted(|| {
        for k in 0..1000 {
            let q = [k as f32 * 1e-3; 3];
            pid.step(q, [0.0; 3], [0.5; 3], [0.0; 3], 0.02).unwrap();
        }
    });
    assert_eq!(allocations, 0);
}
