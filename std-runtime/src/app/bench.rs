//! `qqslam bench`: per-iteration cost of tracking (1024 rays, pose gradient only)
//! and mapping (2048 rays, every gradient + Adam) of the full model, on 1 and 2
//! threads, in the setting of `shared/bench/torch_step_bench.py` (bound
//! [-6, 6]^3, finest hash resolution 400, 2^16 entries per level, 256^3 TSDF,
//! 128 codes, 43 samples per ray, synthetic rays with 5% invalid depth).
//!
//! A mapping iteration is one iteration of the core's [`BundleAdjuster`], the
//! code `qqslam run` maps with: rays drawn from a keyframe store of synthetic
//! frames and from the current frame, keyframe pose gradients, the codebook's
//! diversity loss, and the evaluator's threaded `zero_grads` and
//! `optimizer_step`. Each timed call runs one iteration, so it leaves out the
//! keyframe pose steps taken every `pose_every` iterations (a few 6-vector
//! Adam updates).
//!
//! With several kernel forms ([`qqslam_core::isa`]) the forms take turns
//! iteration by iteration, so a drift of the machine's speed during the run
//! reaches each of them alike.

use crate::engine::parallel::{ThreadedEvaluator, WorkerMemory};
use anyhow::Result;
use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::glam::Vec3;
use qqslam_core::isa::{self, Isa};
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{
    sample_batch, synthetic_rays, MapLearningRates, MapOptimizer, Ray, SceneConfig, SceneModel,
};
use qqslam_core::slam::{
    BundleAdjuster, BundleConfig, GradientRequest, KeyframeStore, KeyframeStoreConfig, PoseAdam,
    PoseAdamConfig, PoseGroups, RayEvaluator,
};
use qqslam_core::Arena;
use serde::Serialize;
use std::time::Instant;

/// Measured milliseconds per iteration.
#[derive(Clone, Debug, Serialize)]
pub struct StepTimes {
    /// Threads.
    pub threads: usize,
    /// Kernel form ([`Isa::name`]).
    pub form: &'static str,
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

/// Keyframes in the mapping benchmark's store (the current frame is the last).
const KEYFRAMES: u32 = 8;

/// A 640 x 480 frame of random colours and of depths distributed as
/// [`synthetic_rays`] draws them (uniform in `[0.5, 3.5)` m, 5% invalid).
fn synthetic_frame(rng: &mut SplitMix64) -> (Vec<u8>, Vec<f32>) {
    let (w, h) = (640, 480);
    let depth = (0..w * h)
        .map(|_| {
            if rng.next_f32() < 0.05 {
                0.0
            } else {
                rng.uniform(0.5, 3.5)
            }
        })
        .collect();
    let rgb = (0..3 * w * h)
        .map(|_| (rng.next_u32() >> 24) as u8)
        .collect();
    (rgb, depth)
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

/// Restores the kernel form active before it when dropped (also on an early
/// error).
struct FormGuard(Isa);

impl FormGuard {
    fn set(form: Isa) -> Self {
        let before = isa::active();
        isa::limit(form);
        FormGuard(before)
    }
}

impl Drop for FormGuard {
    fn drop(&mut self) {
        isa::limit(self.0);
    }
}

/// The kernel forms to time: the active one, or with `all` every form the
/// processor runs up to the active one (`--kernels`), narrowest first.
fn forms(all: bool) -> Vec<Isa> {
    if all && isa::active() > Isa::Build {
        vec![Isa::Build, isa::active()]
    } else {
        vec![isa::active()]
    }
}

/// Times `iters` tracking and mapping iterations in all on `threads` threads,
/// the `forms` taking turns: one entry per form.
pub fn step_times(threads: usize, iters: usize, forms: &[Isa]) -> Result<Vec<StepTimes>> {
    let cfg = bench_config();
    let bundle_cfg = BundleConfig::default();
    let store_cfg = KeyframeStoreConfig {
        max_rays: 1 << 17,
        max_keyframes: KEYFRAMES as usize,
        ..KeyframeStoreConfig::default()
    };
    let plan = SceneModel::plan(&cfg)?
        .then(MapOptimizer::plan(&cfg)?)
        .then(BundleAdjuster::plan(
            &bundle_cfg,
            &cfg,
            store_cfg.max_keyframes,
        )?)
        .then(KeyframeStore::plan(&store_cfg));
    let mut buf = crate::engine::memory::arena_buffer(plan.bytes());
    let mut arena = Arena::new(&mut buf);
    let mut model = SceneModel::new(cfg, &mut arena)?;
    let mut opt = MapOptimizer::new(&cfg, MapLearningRates::default(), &mut arena)?;
    let mut bundle = BundleAdjuster::new(bundle_cfg, &cfg, store_cfg.max_keyframes, &mut arena)?;
    let mut store = KeyframeStore::new(store_cfg, &mut arena)?;
    let mut mem: Vec<WorkerMemory> = (0..threads)
        .map(|_| WorkerMemory::new(&cfg))
        .collect::<Result<_, _>>()?;
    let mut eval = ThreadedEvaluator::new(&cfg, &mut mem)?;
    let mut rng = SplitMix64::new(1234);
    let per_ray = cfg.sampling.per_ray();
    let track_batches: Vec<Vec<Ray>> = (0..4).map(|_| rays(1024, &mut rng)).collect();
    let mut z = vec![0.0f32; 1024 * per_ray];

    let k = Intrinsics::new(600.0, 600.0, 320.0, 240.0, 640, 480)?;
    let (rgb, depth) = synthetic_frame(&mut rng);
    let frame = FrameView::new(
        RgbView::new(k.width, k.height, &rgb)?,
        DepthView::new(k.width, k.height, &depth)?,
    )?;
    let mut current = 0;
    for i in 0..KEYFRAMES {
        let s = i as f32 / KEYFRAMES as f32;
        let pose = Pose::exp([0.2 * s, -0.1 * s, 0.3 * s, 0.1 * s, -0.2 * s, 0.05 * s]);
        current = store.add(&frame, &k, &pose, i, &mut rng)?;
    }
    let mut map_ms = vec![Vec::new(); forms.len()];
    for it in 0..iters + 2 {
        let (f, form) = (it % forms.len(), forms[it % forms.len()]);
        let _form = FormGuard::set(form);
        let t = Instant::now();
        bundle.run(
            &mut model,
            &mut opt,
            &mut store,
            Some((&frame, &k, current)),
            1,
            bundle_cfg.rays,
            true,
            &mut rng,
            &mut eval,
        )?;
        if it >= 2 {
            map_ms[f].push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let mut track_ms = vec![Vec::new(); forms.len()];
    let mut pose = Pose::IDENTITY;
    let mut adam = PoseAdam::new();
    for it in 0..iters + 2 {
        let (f, form) = (it % forms.len(), forms[it % forms.len()]);
        let _form = FormGuard::set(form);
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
            track_ms[f].push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(forms
        .iter()
        .zip(track_ms.into_iter().zip(map_ms))
        .map(|(form, (t, m))| StepTimes {
            threads,
            form: form.name(),
            tracking_ms: median(t),
            mapping_ms: median(m),
        })
        .collect())
}

/// Runs the benchmark and prints a table (and, with reference times, the ratios).
pub fn run(
    threads: &[usize],
    iters: usize,
    all_forms: bool,
    torch_tracking_ms: Option<f64>,
    torch_mapping_ms: Option<f64>,
) -> Result<Vec<StepTimes>> {
    let forms = forms(all_forms);
    // The forms take turns: each gets `iters` iterations of its own.
    let total = iters * forms.len();
    println!("qqslam step benchmark (torch_step_bench.py setting), median of {iters} iterations");
    println!(
        "{:>7} {:>12} {:>14} {:>14}",
        "threads", "kernels", "tracking ms", "mapping ms"
    );
    let mut out = Vec::new();
    for &t in threads {
        let rows = step_times(t, total, &forms)?;
        for s in &rows {
            println!(
                "{:>7} {:>12} {:>14.1} {:>14.1}",
                s.threads, s.form, s.tracking_ms, s.mapping_ms
            );
        }
        if let [narrow, wide] = &rows[..] {
            println!(
                "{:>7} {:>12} {:>13.2}x {:>13.2}x",
                t,
                "speed-up",
                narrow.tracking_ms / wide.tracking_ms,
                narrow.mapping_ms / wide.mapping_ms
            );
        }
        out.extend(rows);
    }
    if all_forms && forms.len() == 1 {
        println!(
            "(one kernel form to time: {}; a wider one needs AVX-512F and `--kernels widest`)",
            forms[0].name()
        );
    }
    if let (Some(tt), Some(tm)) = (torch_tracking_ms, torch_mapping_ms) {
        for s in out.iter().filter(|s| s.form == isa::active().name()) {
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
