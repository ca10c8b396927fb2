//! One mapping iteration (2048 rays x 43 samples) and one tracking iteration
//! (1024 rays, pose gradient only) of the full scene model on one thread, with
//! the split into stages. The setting mirrors `shared/bench/torch_step_bench.py`:
//! bound [-6, 6]^3, finest hash resolution 400, 2^16 entries per level, a 256^3
//! TSDF, 128 codes, synthetic rays with 5% invalid depth.
//!
//! Run: `cargo bench -p qqslam-core --bench mapping`.

use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::render::pose_gradient_about;
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{
    map_iteration_staged, sample_batch, synthetic_rays, ChunkScratch, MapLearningRates,
    MapOptimizer, MapScratch, Ray, SceneConfig, SceneModel, Stage,
};
use qqslam_core::Arena;
use std::time::Instant;

fn rays(n: usize, rng: &mut SplitMix64) -> Vec<Ray> {
    let mut out = vec![Ray::default(); n];
    synthetic_rays(rng, &mut out);
    out
}

const STAGES: [Stage; Stage::ALL.len()] = Stage::ALL;

fn stage_index(s: Stage) -> usize {
    STAGES.iter().position(|&t| t == s).unwrap_or(0)
}

fn main() {
    let bound = SceneBound::new([-6.0; 3], [6.0; 3]);
    let config = SceneConfig {
        query: QueryConfig::for_bound(bound, 12.0 / 400.0),
        ..SceneConfig::default()
    };
    config.validate().unwrap();
    let map_rays = 2048;
    let track_rays = 1024;
    let plan = SceneModel::plan(&config)
        .unwrap()
        .then(MapOptimizer::plan(&config).unwrap())
        .then(MapScratch::plan(&config, map_rays).unwrap());
    println!(
        "arena: {:.1} MiB (model + optimiser + one thread's scratch)",
        plan.bytes() as f64 / (1 << 20) as f64
    );
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut model = SceneModel::new(config, &mut arena).unwrap();
    let mut opt = MapOptimizer::new(&config, MapLearningRates::default(), &mut arena).unwrap();
    let mut scratch = MapScratch::new(&config, map_rays, &mut arena).unwrap();
    let mut rng = SplitMix64::new(7);
    let batches: Vec<Vec<Ray>> = (0..4).map(|_| rays(map_rays, &mut rng)).collect();

    // Mapping.
    let reps = 8;
    let mut stage_secs = [0.0f64; STAGES.len()];
    let mut totals = Vec::new();
    for it in 0..reps + 2 {
        let mut last = Instant::now();
        let start = last;
        let mut local = [0.0f64; STAGES.len()];
        let mut on_stage = |s: Stage| {
            let now = Instant::now();
            local[stage_index(s)] += (now - last).as_secs_f64();
            last = now;
        };
        let terms = map_iteration_staged(
            &mut model,
            &mut opt,
            &batches[it % 4],
            &mut scratch,
            &mut rng,
            &mut on_stage,
        )
        .unwrap();
        let secs = start.elapsed().as_secs_f64();
        if it >= 2 {
            totals.push(secs);
            for (a, b) in stage_secs.iter_mut().zip(local) {
                *a += b;
            }
        }
        if it == 0 {
            println!("first mapping loss {:.5}", terms.total(&config.loss));
        }
    }
    totals.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let median = totals[totals.len() / 2];
    println!(
        "mapping iteration, {map_rays} rays x {} samples, 1 thread: median {:.1} ms",
        config.sampling.per_ray(),
        median * 1e3
    );
    let sum: f64 = stage_secs.iter().sum();
    for (s, t) in STAGES.iter().zip(stage_secs) {
        println!(
            "  {:<18} {:6.1} ms  {:5.1}%",
            format!("{s:?}"),
            t / reps as f64 * 1e3,
            100.0 * t / sum
        );
    }

    // Tracking: frozen model, gradient to the sample points only.
    let track = rays(track_rays, &mut rng);
    let per_ray = config.sampling.per_ray();
    let mut z = vec![0.0f32; track_rays * per_ray];
    let mut chunk_buf = vec![0u8; ChunkScratch::plan(&config).unwrap().bytes()];
    let mut chunk_arena = Arena::new(&mut chunk_buf);
    let mut chunk = ChunkScratch::new(&config, &mut chunk_arena).unwrap();
    let mut times = Vec::new();
    for _ in 0..reps + 2 {
        let start = Instant::now();
        let norm = sample_batch(&config, &track, &mut z, &mut rng).unwrap();
        let mut g = [0.0f32; 6];
        for (c, zc) in track
            .chunks(config.chunk_rays)
            .zip(z.chunks(config.chunk_rays * per_ray))
        {
            model
                .chunk_loss(c, zc, &norm, z.len(), &mut chunk, None, true)
                .unwrap();
            let pg = pose_gradient_about(
                chunk.points(),
                chunk.point_grads(),
                zc.len(),
                qqslam_core::glam::Vec3::ZERO,
            );
            for j in 0..6 {
                g[j] += pg[j];
            }
        }
        std::hint::black_box(g);
        times.push(start.elapsed().as_secs_f64());
    }
    times.drain(..2);
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!(
        "tracking iteration, {track_rays} rays, 1 thread: median {:.1} ms",
        times[times.len() / 2] * 1e3
    );
}
