//! `qqslam bench`: per-iteration cost of tracking (1024 rays, pose gradient only)
//! and mapping (2048 rays, every gradient + Adam) of the full model, on 1 and 2
//! threads, in the setting of `shared/bench/torch_step_bench.py` (bound
//! [-6, 6]^3, finest hash resolution 400, 2^16 entries per level, 256^3 TSDF,
//! 128 codes, 43 samples per ray, synthetic rays with 5% invalid depth).

use crate::engine::parallel::{ThreadedEvaluator, WorkerMemory};
use anyhow::Result;
use qqslam_core::camera::Pose;
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::glam::Vec3;
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{
    sample_batch, synthetic_rays, MapLearningRates, MapOptimizer, ModelGrads, Ray, SceneConfig,
    SceneModel,
};
use qqslam_core::slam::{GradientRequest, PoseAdam, PoseAdamConfig, PoseGroups, RayEvaluator};
use qqslam_core::Arena;
use serde::Serialize;
use std::time::Instant;

/// Measured milliseconds per iteration.
#[derive(Clone, Debug, Serialize)]
pub struct StepTimes {
    /// Threads.
    pub threads: usize,
    /// Tracking iteration (1024 rays), median ms.
    pub tracking_ms: f64,
    /// Mapping iteration (2048 rays), median ms.
    pub mapping_ms: f64,
}

fn rays(n: usize, rng: &mut SplitMix64) -> Vec<Ray> {
    let mut out = vec![Ray::default(); n];
    synthetic_rays(rng, &mut out);
    out
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The benchmark's scene configuration.
pub fn bench_config() -> SceneConfig {
    let bound = SceneBound::new([-6.0; 3], [6.0; 3]);
    SceneConfig {
        query: QueryConfig::for_bound(bound, 12.0 / 400.0),
        ..SceneConfig::default()
    }
}

/// Times `iters` tracking and mapping iterations on `threads` threads.
pub fn step_times(threads: usize, iters: usize) -> Result<StepTimes> {
    let cfg = bench_config();
    let plan = SceneModel::plan(&cfg)?
        .then(MapOptimizer::plan(&cfg)?)
        .then(ModelGrads::plan(&cfg)?);
    let mut buf = crate::engine::memory::arena_buffer(plan.bytes());
    let mut arena = Arena::new(&mut buf);
    let mut model = SceneModel::new(cfg, &mut arena)?;
    let mut opt = MapOptimizer::new(&cfg, MapLearningRates::default(), &mut arena)?;
    let mut grads = ModelGrads::new(&cfg, &mut arena)?;
    let mut mem: Vec<WorkerMemory> = (0..threads)
        .map(|_| WorkerMemory::new(&cfg))
        .collect::<Result<_, _>>()?;
    let mut eval = ThreadedEvaluator::new(&cfg, &mut mem)?;
    let mut rng = SplitMix64::new(1234);
    let per_ray = cfg.sampling.per_ray();
    let map_batches: Vec<Vec<Ray>> = (0..4).map(|_| rays(2048, &mut rng)).collect();
    let track_batches: Vec<Vec<Ray>> = (0..4).map(|_| rays(1024, &mut rng)).collect();
    let mut z = vec![0.0f32; 2048 * per_ray];

    let mut map_ms = Vec::new();
    for it in 0..iters + 2 {
        let b = &map_batches[it % 4];
        let t = Instant::now();
        let zb = &mut z[..b.len() * per_ray];
        let norm = sample_batch(&cfg, b, zb, &mut rng)?;
        eval.zero_grads(&mut grads);
        let mut pose_g = [[0.0f32; 6]; 1];
        let centres = [Vec3::ZERO];
        let groups = vec![0u16; b.len()];
        let poses = Some(PoseGroups {
            groups: Some(&groups),
            centres: &centres,
            grads: &mut pose_g,
        });
        eval.evaluate(
            &model,
            b,
            zb,
            &norm,
            GradientRequest::Map {
                grads: &mut grads,
                poses,
            },
        )?;
        model
            .encoder()
            .diversity_loss(-cfg.loss.diversity, Some(grads.codes))?;
        eval.optimizer_step(&mut opt, &mut model, &grads)?;
        if it >= 2 {
            map_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let mut track_ms = Vec::new();
    let mut pose = Pose::IDENTITY;
    let mut adam = PoseAdam::new();
    for it in 0..iters + 2 {
        let b = &track_batches[it % 4];
        let t = Instant::now();
        let zb = &mut z[..b.len() * per_ray];
        let norm = sample_batch(&cfg, b, zb, &mut rng)?;
        let mut g = [[0.0f32; 6]; 1];
        let centres = [Vec3::ZERO];
        eval.evaluate(
            &model,
            b,
            zb,
            &norm,
            GradientRequest::Pose(PoseGroups {
                groups: None,
                centres: &centres,
                grads: &mut g,
            }),
        )?;
        adam.step(&PoseAdamConfig::default(), &mut pose, g[0]);
        if it >= 2 {
            track_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(StepTimes {
        threads,
        tracking_ms: median(track_ms),
        mapping_ms: median(map_ms),
    })
}

/// Runs the benchmark and prints a table (and, with reference times, the ratios).
pub fn run(
    threads: &[usize],
    iters: usize,
    torch_tracking_ms: Option<f64>,
    torch_mapping_ms: Option<f64>,
) -> Result<Vec<StepTimes>> {
    println!("qqslam step benchmark (torch_step_bench.py setting), median of {iters} iterations");
    println!(
        "{:>7} {:>14} {:>14}",
        "threads", "tracking ms", "mapping ms"
    );
    let mut out = Vec::new();
    for &t in threads {
        let s = step_times(t, iters)?;
        println!(
            "{:>7} {:>14.1} {:>14.1}",
            s.threads, s.tracking_ms, s.mapping_ms
        );
        out.push(s);
    }
    if let (Some(tt), Some(tm)) = (torch_tracking_ms, torch_mapping_ms) {
        for s in &out {
            println!(
                "PyTorch / qqslam on {} threads: tracking {:.1}x, mapping {:.1}x (PyTorch {tt:.1} / {tm:.1} ms)",
                s.threads,
                tt / s.tracking_ms,
                tm / s.mapping_ms
            );
        }
    }
    Ok(out)
}
