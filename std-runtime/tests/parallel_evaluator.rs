//! The threaded evaluator computes the same loss and gradients as the serial one.

use qqslam::engine::parallel::{ThreadedEvaluator, WorkerMemory};
use qqslam_core::camera::Pose;
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::glam::Vec3;
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{
    sample_batch, MapLearningRates, MapOptimizer, ModelGrads, Ray, SceneConfig, SceneModel,
};
use qqslam_core::slam::{GradientRequest, PoseGroups, RayEvaluator, SerialEvaluator};
use qqslam_core::tsdf::TsdfConfig;
use qqslam_core::Arena;

fn config() -> SceneConfig {
    let bound = SceneBound::new([-2.0; 3], [2.0; 3]);
    let mut query = QueryConfig::for_bound(bound, 0.05);
    query.grid.log2_table_size = 12;
    query.tsdf_volume = TsdfConfig {
        resolution: 32,
        ..TsdfConfig::default()
    };
    SceneConfig {
        query,
        chunk_rays: 8,
        ..SceneConfig::default()
    }
}

fn rays(n: usize, rng: &mut SplitMix64) -> Vec<Ray> {
    let pose = Pose::exp([0.1, -0.1, 0.2, 0.1, 0.2, -0.1]);
    (0..n)
        .map(|_| {
            let dir = pose.transform_vector(Vec3::new(
                rng.uniform(-0.5, 0.5),
                rng.uniform(-0.4, 0.4),
                1.0,
            ));
            Ray {
                origin: pose.translation.into(),
                dir: dir.into(),
                rgb: [rng.next_f32(), 0.5, rng.next_f32()],
                depth: rng.uniform(0.5, 1.5),
            }
        })
        .collect()
}

#[test]
fn two_threads_match_one() {
    let cfg = config();
    let plan = SceneModel::plan(&cfg)
        .unwrap()
        .then(ModelGrads::plan(&cfg).unwrap())
        .then(ModelGrads::plan(&cfg).unwrap());
    let plan = plan.then(SerialEvaluator::plan(&cfg).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let model = SceneModel::new(cfg, &mut arena).unwrap();
    let mut g_serial = ModelGrads::new(&cfg, &mut arena).unwrap();
    let mut g_thread = ModelGrads::new(&cfg, &mut arena).unwrap();
    let mut serial = SerialEvaluator::new(&cfg, &mut arena).unwrap();
    let mut memory: Vec<WorkerMemory> = (0..2).map(|_| WorkerMemory::new(&cfg).unwrap()).collect();
    let mut threaded = ThreadedEvaluator::new(&cfg, &mut memory).unwrap();

    let mut rng = SplitMix64::new(4);
    let batch = rays(100, &mut rng);
    let groups: Vec<u16> = (0..100).map(|i| (i % 3) as u16).collect();
    let centres = [Vec3::ZERO, Vec3::X, Vec3::Y];
    let mut z = vec![0.0; 100 * cfg.sampling.per_ray()];
    let norm = sample_batch(&cfg, &batch, &mut z, &mut rng).unwrap();

    let mut p_serial = [[0.0f32; 6]; 3];
    let mut p_thread = [[0.0f32; 6]; 3];
    g_serial.zero();
    g_thread.zero();
    let pg = PoseGroups {
        groups: Some(&groups),
        centres: &centres,
        grads: &mut p_serial,
    };
    let a = serial
        .evaluate(
            &model,
            &batch,
            &z,
            &norm,
            GradientRequest::Map {
                grads: &mut g_serial,
                poses: Some(pg),
            },
        )
        .unwrap();
    let pg = PoseGroups {
        groups: Some(&groups),
        centres: &centres,
        grads: &mut p_thread,
    };
    let b = threaded
        .evaluate(
            &model,
            &batch,
            &z,
            &norm,
            GradientRequest::Map {
                grads: &mut g_thread,
                poses: Some(pg),
            },
        )
        .unwrap();
    let (la, lb) = (a.total(&cfg.loss), b.total(&cfg.loss));
    assert!((la - lb).abs() <= 1e-9 * la.abs(), "{la} vs {lb}");
    let close = |x: &[f32], y: &[f32]| {
        let scale = x.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
        x.iter().zip(y).all(|(p, q)| (p - q).abs() <= 1e-5 * scale)
    };
    assert!(close(g_serial.table, g_thread.table));
    assert!(close(g_serial.sdf, g_thread.sdf));
    assert!(close(g_serial.rgb, g_thread.rgb));
    assert!(close(g_serial.codes, g_thread.codes));
    for (p, q) in p_serial.iter().zip(&p_thread) {
        assert!(close(p, q), "{p:?} vs {q:?}");
    }
    assert!(g_serial.table.iter().any(|&v| v != 0.0));
}

/// The threaded zeroing and Adam step (the hash table split across threads) give
/// bit for bit what the serial ones give, step after step.
#[test]
fn threaded_optimizer_step_is_the_serial_step() {
    let cfg = config();
    let plan = SceneModel::plan(&cfg)
        .unwrap()
        .then(SceneModel::plan(&cfg).unwrap())
        .then(MapOptimizer::plan(&cfg).unwrap())
        .then(MapOptimizer::plan(&cfg).unwrap())
        .then(ModelGrads::plan(&cfg).unwrap())
        .then(SerialEvaluator::plan(&cfg).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut model_a = SceneModel::new(cfg, &mut arena).unwrap();
    let mut model_b = SceneModel::new(cfg, &mut arena).unwrap();
    let rates = MapLearningRates::default();
    let mut opt_a = MapOptimizer::new(&cfg, rates, &mut arena).unwrap();
    let mut opt_b = MapOptimizer::new(&cfg, rates, &mut arena).unwrap();
    let mut grads = ModelGrads::new(&cfg, &mut arena).unwrap();
    let mut serial = SerialEvaluator::new(&cfg, &mut arena).unwrap();
    let mut memory: Vec<WorkerMemory> = (0..2).map(|_| WorkerMemory::new(&cfg).unwrap()).collect();
    let mut threaded = ThreadedEvaluator::new(&cfg, &mut memory).unwrap();
    assert!(
        grads.table.len() >= 1 << 17,
        "the table must be big enough to split"
    );
    let mut rng = SplitMix64::new(9);
    for step in 0..3 {
        let batch = rays(40, &mut rng);
        let mut z = vec![0.0; 40 * cfg.sampling.per_ray()];
        let norm = sample_batch(&cfg, &batch, &mut z, &mut rng).unwrap();
        grads.table.fill(1.0);
        threaded.zero_grads(&mut grads);
        assert!(grads.table.iter().all(|&v| v == 0.0));
        serial
            .evaluate(
                &model_a,
                &batch,
                &z,
                &norm,
                GradientRequest::Map {
                    grads: &mut grads,
                    poses: None,
                },
            )
            .unwrap();
        assert!(grads.table.iter().any(|&v| v != 0.0));
        opt_a.step(&mut model_a, &grads).unwrap();
        threaded
            .optimizer_step(&mut opt_b, &mut model_b, &grads)
            .unwrap();
        let ta = model_a.encoder().grid().table();
        let tb = model_b.encoder().grid().table();
        assert!(ta == tb, "table differs after step {step}");
        assert!(model_a.sdf_params() == model_b.sdf_params());
        assert!(model_a.rgb_params() == model_b.rgb_params());
        assert!(model_a.encoder().codebook().codes() == model_b.encoder().codebook().codes());
    }
}

/// A tracking batch (one pose, no map gradients) gives the same bits on any
/// number of threads, and with the lender busy or idle: the concurrent
/// schedule's tracker relies on this to borrow the mapper's idle core and stay
/// deterministic.
#[test]
fn tracking_batch_is_bit_identical_on_any_thread_count() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let cfg = config();
    let plan = SceneModel::plan(&cfg)
        .unwrap()
        .then(SerialEvaluator::plan(&cfg).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let model = SceneModel::new(cfg, &mut arena).unwrap();
    let mut serial = SerialEvaluator::new(&cfg, &mut arena).unwrap();
    let mut rng = SplitMix64::new(9);
    // 101 rays: 13 chunks of 8, the last one short.
    let batch = rays(101, &mut rng);
    let mut z = vec![0.0; batch.len() * cfg.sampling.per_ray()];
    let norm = sample_batch(&cfg, &batch, &mut z, &mut rng).unwrap();
    let centres = [Vec3::new(0.1, -0.1, 0.2)];
    let track = |eval: &mut dyn RayEvaluator| {
        let mut g = [[0.0f32; 6]; 1];
        let t = eval
            .evaluate(
                &model,
                &batch,
                &z,
                &norm,
                GradientRequest::Pose(PoseGroups {
                    groups: None,
                    centres: &centres,
                    grads: &mut g,
                }),
            )
            .unwrap();
        (t.total(&cfg.loss).to_bits(), g[0].map(f32::to_bits))
    };
    let reference = track(&mut serial);
    assert_ne!(reference.1, [0u32; 6]);
    let busy = AtomicUsize::new(0);
    for threads in 1..=3 {
        let mut memory: Vec<WorkerMemory> = (0..threads)
            .map(|_| WorkerMemory::new(&cfg).unwrap())
            .collect();
        let mut threaded = ThreadedEvaluator::new(&cfg, &mut memory)
            .unwrap()
            .lend_while_idle(&busy);
        for b in [0, 1, 0] {
            busy.store(b, Ordering::Relaxed);
            assert_eq!(
                track(&mut threaded),
                reference,
                "{threads} threads, busy {b}"
            );
        }
        let single = if threads > 1 { 1 } else { 0 };
        assert_eq!(threaded.single_thread_calls(), single);
    }
}
