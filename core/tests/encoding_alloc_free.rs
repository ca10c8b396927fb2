//! The encode + backward path never allocates: a counting global allocator
//! counts allocations made on the test thread while a flag is set.

use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::encoding::{QueryConfig, QueryEncoder, QueryGrads, QueryScratch, SceneBound};
use qqslam_core::rng::SplitMix64;
use qqslam_core::tsdf::{TsdfConfig, TsdfVolume};
use qqslam_core::Arena;
#[path = "common/counting_alloc.rs"]
mod counting_alloc;

use counting_alloc::counted;

#[test]
fn counting_allocator_sees_allocations() {
    let (_, n) = counted(|| std::hint::black_box(vec![1u8; 10]));
    assert!(n >= 1, "the counter must be able to fail");
}

#[test]
fn query_forward_losses_backward_and_fusion_do_not_allocate() {
    let bound = SceneBound::new([-1.0; 3], [1.0; 3]);
    let cfg = QueryConfig::for_bound(bound, 0.02);
    let n = 1000;
    let tcfg = TsdfConfig {
        resolution: 64,
        ..TsdfConfig::default()
    };
    let mut mbuf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut sbuf = vec![0u8; QueryScratch::plan(&cfg, n).bytes()];
    let mut tbuf = vec![0u8; TsdfVolume::plan(&tcfg).bytes()];
    let mut marena = Arena::new(&mut mbuf);
    let mut sarena = Arena::new(&mut sbuf);
    let mut tarena = Arena::new(&mut tbuf);
    let mut enc = QueryEncoder::new(cfg, &mut marena).unwrap();
    let mut scratch = QueryScratch::new(&cfg, n, &mut sarena).unwrap();
    let mut vol = TsdfVolume::new(tcfg, bound, &mut tarena).unwrap();
    let k = Intrinsics::new(50.0, 50.0, 31.5, 23.5, 64, 48).unwrap();
    let depth = vec![1.2f32; 64 * 48];
    let dv = DepthView::new(64, 48, &depth).unwrap();
    let pose = Pose {
        rotation: glam::Mat3::IDENTITY,
        translation: glam::Vec3::new(0.0, 0.0, -0.5),
    };
    let mut rng = SplitMix64::new(1);
    let points: Vec<f32> = (0..3 * n).map(|_| rng.uniform(-0.9, 0.9)).collect();
    let mut out = vec![0f32; cfg.input_dim() * n];
    let d_in: Vec<f32> = (0..cfg.input_dim() * n)
        .map(|_| rng.uniform(-1.0, 1.0))
        .collect();
    let mut table_grad = vec![0f32; enc.grid().table().len()];
    let mut code_grad = vec![0f32; enc.codebook().codes().len()];
    let mut d_points = vec![0f32; 3 * n];

    let (r, allocs) = counted(|| -> Result<(), Box<dyn std::error::Error>> {
        vol.fuse(&dv, &k, &pose)?;
        vol.refuse(&dv, &k, &pose, &pose)?;
        for _ in 0..2 {
            enc.forward(&points, n, Some(&vol), &mut scratch, &mut out)?;
            enc.commitment_loss(&mut scratch, 0.06, Some(&mut code_grad))?;
            enc.diversity_loss(-1e-4, Some(&mut code_grad))?;
            enc.backward(
                &d_in,
                &mut scratch,
                QueryGrads {
                    table: Some(&mut table_grad),
                    points: Some(&mut d_points),
                },
            )?;
            enc.record_usage(&scratch);
            enc.codebook_mut().renormalize();
            // Tracking: point gradients only.
            enc.forward(&points, n, Some(&vol), &mut scratch, &mut out)?;
            enc.backward(
                &d_in,
                &mut scratch,
                QueryGrads {
                    table: None,
                    points: Some(&mut d_points),
                },
            )?;
        }
        Ok(())
    });
    assert!(r.is_ok(), "{r:?}");
    assert_eq!(allocs, 0, "the query path allocated {allocs} times");
    assert!(table_grad.iter().any(|&g| g != 0.0));
    assert!(d_points.iter().any(|&g| g != 0.0));
    assert!(
        out[cfg.tsdf_row() * n..]
            .iter()
            .any(|&t| t != (1.0f32).tanh()),
        "TSDF row sees the fused plane"
    );
}
