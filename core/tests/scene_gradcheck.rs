//! End-to-end finite-difference check of the scene model: the total loss of a
//! batch of rays (query -> f_s -> f_c -> render -> loss) against the analytic
//! gradients for a sample of parameters of every group and for the camera pose.
//!
//! Coordinate quantization and the codebook are straight-through estimators
//! (their true derivative is zero almost everywhere), so this check runs with
//! both switched off; their straight-through behaviour is tested in the encoding
//! tests, and the codebook's own losses against finite differences there.

mod common;

use common::TestRng;
use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::glam::{Mat3, Vec3};
use qqslam_core::render::{camera_ray, SamplingConfig};
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{sample_batch, ChunkScratch, ModelGrads, Ray, SceneConfig, SceneModel};
use qqslam_core::slam::{evaluate_chunks, GradientRequest, PoseGroups};
use qqslam_core::tsdf::TsdfConfig;
use qqslam_core::Arena;

fn config() -> SceneConfig {
    let bound = SceneBound::new([-1.5, -1.5, -0.5], [1.5, 1.5, 3.5]);
    let mut query = QueryConfig::for_bound(bound, 0.1);
    query.grid.log2_table_size = 12;
    query.tsdf_volume = TsdfConfig {
        resolution: 40,
        ..TsdfConfig::default()
    };
    query.quantize_coords = false;
    query.use_codebook = false;
    SceneConfig {
        query,
        sampling: SamplingConfig {
            near: 0.3,
            far: 3.2,
            ..SamplingConfig::default()
        },
        chunk_rays: 4,
        ..SceneConfig::default()
    }
}

fn rays_for(k: &Intrinsics, pose: &Pose, pixels: &[(f32, f32)], obs: &[[f32; 4]]) -> Vec<Ray> {
    pixels
        .iter()
        .zip(obs)
        .map(|(&(u, v), o)| {
            let (origin, dir) = camera_ray(k, pose, u, v);
            Ray {
                origin: origin.into(),
                dir: dir.into(),
                rgb: [o[0], o[1], o[2]],
                depth: o[3],
            }
        })
        .collect()
}

#[test]
fn total_loss_gradient_matches_finite_differences() {
    let cfg = config();
    let mut plan = SceneModel::plan(&cfg)
        .unwrap()
        .then(ChunkScratch::plan(&cfg).unwrap());
    plan = plan.then(ModelGrads::plan(&cfg).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut model = SceneModel::new(cfg, &mut arena).unwrap();
    let mut scratch = ChunkScratch::new(&cfg, &mut arena).unwrap();
    let mut grads = ModelGrads::new(&cfg, &mut arena).unwrap();

    // A fronto-parallel wall at z = 2 m, fused into the TSDF prior.
    let k = Intrinsics::new(20.0, 20.0, 8.0, 6.0, 16, 12).unwrap();
    let pose = Pose {
        rotation: Mat3::from_rotation_y(0.05),
        translation: Vec3::new(0.05, -0.02, 0.0),
    };
    let depth = vec![2.0f32; 16 * 12];
    model
        .tsdf_mut()
        .fuse(&DepthView::new(16, 12, &depth).unwrap(), &k, &pose)
        .unwrap();
    let mut rng = TestRng::new(21);
    // Table values large enough that the features matter.
    for v in model.encoder_mut().grid_mut().table_mut() {
        *v = rng.range(-0.3, 0.3);
    }
    let pixels: Vec<(f32, f32)> = (0..8)
        .map(|_| (rng.range(1.0, 15.0), rng.range(1.0, 11.0)))
        .collect();
    let obs: Vec<[f32; 4]> = (0..8)
        .map(|i| {
            [
                rng.uniform(),
                rng.uniform(),
                rng.uniform(),
                if i == 5 { 0.0 } else { rng.range(1.9, 2.1) },
            ]
        })
        .collect();
    let rays = rays_for(&k, &pose, &pixels, &obs);
    let per_ray = cfg.sampling.per_ray();
    let mut z = vec![0.0; rays.len() * per_ray];
    let norm = sample_batch(&cfg, &rays, &mut z, &mut SplitMix64::new(3)).unwrap();
    let total_points = z.len();

    let loss_of = |model: &SceneModel<'_>, rays: &[Ray], scratch: &mut ChunkScratch<'_>| -> f64 {
        let mut total = 0.0f64;
        for (c, zc) in rays
            .chunks(cfg.chunk_rays)
            .zip(z.chunks(cfg.chunk_rays * per_ray))
        {
            let t = model
                .chunk_loss(c, zc, &norm, total_points, scratch, None, false)
                .unwrap();
            total += t.total(&cfg.loss);
        }
        total
    };

    // Analytic gradients, through the evaluator the SLAM loop uses.
    grads.zero();
    let mut pose_g = [[0.0f32; 6]; 1];
    let centres = [pose.translation];
    let poses = PoseGroups {
        groups: None,
        centres: &centres,
        grads: &mut pose_g,
    };
    evaluate_chunks(
        &model,
        &rays,
        &z,
        &norm,
        total_points,
        &mut scratch,
        GradientRequest::Map {
            grads: &mut grads,
            poses: Some(poses),
        },
    )
    .unwrap();
    let pose_grad = pose_g[0].map(f64::from);
    let table_grad = grads.table.to_vec();
    let sdf_grad = grads.sdf.to_vec();
    let rgb_grad = grads.rgb.to_vec();

    // Without point gradients the model skips work on the point-only rows: the
    // parameter gradients must not change.
    grads.zero();
    evaluate_chunks(
        &model,
        &rays,
        &z,
        &norm,
        total_points,
        &mut scratch,
        GradientRequest::Map {
            grads: &mut grads,
            poses: None,
        },
    )
    .unwrap();
    for (a, b) in [
        (&table_grad, &*grads.table),
        (&sdf_grad, &*grads.sdf),
        (&rgb_grad, &*grads.rgb),
    ] {
        let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(
            a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-6 * scale),
            "parameter gradients depend on point_grads"
        );
    }

    let mut worst = Vec::new();
    let mut check = |name: &str, num: f64, ana: f64, scale: f64| {
        let err = (num - ana).abs() / num.abs().max(ana.abs()).max(scale);
        worst.push((err, format!("{name}: numeric {num:.6e} analytic {ana:.6e}")));
    };

    // Parameters: the entries with the largest gradients of each group (the
    // informative ones), perturbed in place.
    let top = |g: &[f32], m: usize| {
        let mut idx: Vec<usize> = (0..g.len()).collect();
        idx.sort_by(|&a, &b| g[b].abs().partial_cmp(&g[a].abs()).unwrap());
        idx.truncate(m);
        idx
    };
    let h = 1e-3f32;
    for i in top(&table_grad, 12) {
        let old = model.encoder().grid().table()[i];
        model.encoder_mut().grid_mut().table_mut()[i] = old + h;
        let a = loss_of(&model, &rays, &mut scratch);
        model.encoder_mut().grid_mut().table_mut()[i] = old - h;
        let b = loss_of(&model, &rays, &mut scratch);
        model.encoder_mut().grid_mut().table_mut()[i] = old;
        check(
            "table",
            (a - b) / (2.0 * h as f64),
            table_grad[i] as f64,
            1e-3,
        );
    }
    for i in top(&sdf_grad, 12) {
        let old = model.sdf_params()[i];
        model.sdf_params_mut()[i] = old + h;
        let a = loss_of(&model, &rays, &mut scratch);
        model.sdf_params_mut()[i] = old - h;
        let b = loss_of(&model, &rays, &mut scratch);
        model.sdf_params_mut()[i] = old;
        check("sdf", (a - b) / (2.0 * h as f64), sdf_grad[i] as f64, 1e-3);
    }
    for i in top(&rgb_grad, 12) {
        let old = model.rgb_params()[i];
        model.rgb_params_mut()[i] = old + h;
        let a = loss_of(&model, &rays, &mut scratch);
        model.rgb_params_mut()[i] = old - h;
        let b = loss_of(&model, &rays, &mut scratch);
        model.rgb_params_mut()[i] = old;
        check("rgb", (a - b) / (2.0 * h as f64), rgb_grad[i] as f64, 1e-3);
    }
    // Pose: translation, then rotation about the camera centre.
    let ph = 1e-5f32;
    for j in 0..6 {
        let perturbed = |s: f32| {
            let mut p = pose;
            if j < 3 {
                p.translation[j] += s;
            } else {
                let mut w = [0.0f32; 6];
                w[j] = s;
                p.rotation = Pose::exp(w).rotation * pose.rotation;
            }
            rays_for(&k, &p, &pixels, &obs)
        };
        let a = loss_of(&model, &perturbed(ph), &mut scratch);
        let b = loss_of(&model, &perturbed(-ph), &mut scratch);
        let scale = pose_grad.iter().fold(0.0f64, |m, v| m.max(v.abs())) * 0.1;
        check("pose", (a - b) / (2.0 * ph as f64), pose_grad[j], scale);
    }
    worst.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap());
    for (e, s) in worst.iter().take(5) {
        eprintln!("{e:.3e}  {s}");
    }
    assert!(
        worst[0].0 < 3e-2,
        "worst relative error {:.3e}: {}",
        worst[0].0,
        worst[0].1
    );
}

#[test]
fn rendering_without_gradients_gives_the_terms_and_renders_of_a_gradient_pass() {
    // The model as the runs use it: quantized coordinates and the codebook on,
    // so the commitment term (computed with the backward passes otherwise) counts.
    let mut cfg = config();
    cfg.query.quantize_coords = true;
    cfg.query.use_codebook = true;
    let plan = SceneModel::plan(&cfg)
        .unwrap()
        .then(ChunkScratch::plan(&cfg).unwrap())
        .then(ModelGrads::plan(&cfg).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut model = SceneModel::new(cfg, &mut arena).unwrap();
    let mut scratch = ChunkScratch::new(&cfg, &mut arena).unwrap();
    let mut grads = ModelGrads::new(&cfg, &mut arena).unwrap();
    let k = Intrinsics::new(20.0, 20.0, 8.0, 6.0, 16, 12).unwrap();
    let pose = Pose::IDENTITY;
    let depth = vec![2.0f32; 16 * 12];
    model
        .tsdf_mut()
        .fuse(&DepthView::new(16, 12, &depth).unwrap(), &k, &pose)
        .unwrap();
    let mut rng = TestRng::new(5);
    for v in model.encoder_mut().grid_mut().table_mut() {
        *v = rng.range(-0.3, 0.3);
    }
    let pixels: Vec<(f32, f32)> = (0..12)
        .map(|_| (rng.range(1.0, 15.0), rng.range(1.0, 11.0)))
        .collect();
    let obs: Vec<[f32; 4]> = (0..12)
        .map(|_| {
            [
                rng.uniform(),
                rng.uniform(),
                rng.uniform(),
                rng.range(1.9, 2.1),
            ]
        })
        .collect();
    let rays = rays_for(&k, &pose, &pixels, &obs);
    let per_ray = cfg.sampling.per_ray();
    let mut z = vec![0.0; rays.len() * per_ray];
    let norm = sample_batch(&cfg, &rays, &mut z, &mut SplitMix64::new(9)).unwrap();
    let mut commitment = 0.0;
    for (c, zc) in rays
        .chunks(cfg.chunk_rays)
        .zip(z.chunks(cfg.chunk_rays * per_ray))
    {
        let only = model
            .chunk_loss(c, zc, &norm, z.len(), &mut scratch, None, false)
            .unwrap();
        let rendered = scratch.rendered().to_vec();
        grads.zero();
        let full = model
            .chunk_loss(c, zc, &norm, z.len(), &mut scratch, Some(&mut grads), false)
            .unwrap();
        assert_eq!(only, full, "the terms of a render-only pass");
        assert_eq!(rendered, scratch.rendered(), "colour and depth");
        commitment += only.commitment;
    }
    assert!(commitment > 0.0, "the codebook term was not computed");
}
