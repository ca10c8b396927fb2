//! Culling a mesh to the surface the cameras measured, on the bundled
//! synthetic fixture: its room mesh (`gt_mesh.ply`) plus floaters (a shrunken
//! copy of the room, in free space) against its depth images.

use glam::Vec3;
use qqslam::dataset::{open, LoadOptions};
use qqslam::engine::extract::cull_to_observed;
use qqslam::eval::mesh_metrics::{mesh_metrics, nearest_distances};
use qqslam::mesh::cull::{cull_points, CullParams, DepthRule, View};
use qqslam::mesh::ply::read_ply;
use qqslam::mesh::Mesh;
use qqslam_core::camera::{DepthView, Pose};
use qqslam_core::encoding::SceneBound;
use qqslam_core::tsdf::{TsdfConfig, TsdfVolume};
use qqslam_core::Arena;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/synthetic-tum")
}

#[test]
fn culling_keeps_the_measured_room_and_drops_floaters() {
    let ds = open(&fixture(), LoadOptions::default()).unwrap();
    let k = ds.intrinsics();
    let room = read_ply(&fixture().join("gt_mesh.ply")).unwrap();
    // The room shrunk by 20% about its centre: every wall, the table and the
    // sphere move into free space.
    let centre = Vec3::new(0.0, 0.0, 1.25);
    let mut mesh = room.clone();
    let n = room.vertices.len() as u32;
    mesh.vertices
        .extend(room.vertices.iter().map(|&p| centre + (p - centre) * 0.8));
    mesh.faces
        .extend(room.faces.iter().map(|f| f.map(|i| i + n)));
    if let (Some(c), Some(rc)) = (mesh.colors.as_mut(), room.colors.as_ref()) {
        c.extend_from_slice(rc);
    }
    let views: Vec<(usize, Pose)> = (0..ds.len())
        .step_by(5)
        .map(|i| (i, ds.gt_pose(i).unwrap()))
        .collect();
    let c = CullParams {
        intrinsics: k,
        near: 0.05,
        far: 6.0,
        rule: DepthRule::NearSurface { band: 0.05 },
    };
    // The TSDF prior of the same views.
    let bound = SceneBound::new([-1.6, -1.5, 0.0], [1.6, 1.5, 2.5]);
    let tcfg = TsdfConfig {
        resolution: 64,
        ..TsdfConfig::default()
    };
    let mut mem = vec![0u8; TsdfVolume::plan(&tcfg).bytes()];
    let mut arena = Arena::new(&mut mem);
    let mut tsdf = TsdfVolume::new(tcfg, bound, &mut arena).unwrap();
    let mut depths = Vec::new();
    for &(i, pose) in &views {
        let f = ds.frame(i).unwrap();
        tsdf.fuse(
            &DepthView::new(f.width, f.height, &f.depth).unwrap(),
            &k,
            &pose,
        )
        .unwrap();
        depths.push(f.depth);
    }
    // What the cameras saw of the room: dense samples of it not hidden from every view.
    let gt = room.sample_surface(200_000, 5);
    let seen_views: Vec<View<'_>> = views
        .iter()
        .zip(&depths)
        .map(|(&(_, pose), d)| View {
            pose,
            depth: Some(d),
        })
        .collect();
    let visible = cull_points(
        &gt,
        &seen_views,
        &CullParams {
            rule: DepthRule::NotOccluded { tolerance: 0.02 },
            ..c
        },
    );
    assert!(visible.len() > gt.len() / 20 && visible.len() < gt.len());
    let score = |m: &Mesh| mesh_metrics(&m.sample_surface(20_000, 3), &visible, 0.05);
    let before = score(&mesh);
    for tsdf in [None, Some(&tsdf)] {
        let kept = cull_to_observed(&mesh, tsdf, ds.as_ref(), &views, &c, 2).unwrap();
        let after = score(&kept);
        eprintln!(
            "TSDF {}: faces {}/{}, precision {:.4} (before {:.4}), completion ratio {:.4} (before {:.4})",
            tsdf.is_some(),
            kept.faces.len(),
            mesh.faces.len(),
            after.precision_ratio,
            before.precision_ratio,
            after.completion_ratio,
            before.completion_ratio
        );
        assert!(before.precision_ratio < 0.7, "{before:?}");
        assert!(after.precision_ratio > 0.99, "{after:?}");
        assert!(after.completion_ratio > 0.97, "{after:?}");
        // No floater face survives far from the room.
        let centroids: Vec<Vec3> = kept
            .faces
            .iter()
            .map(|f| f.iter().map(|&i| kept.vertices[i as usize]).sum::<Vec3>() / 3.0)
            .collect();
        let far = nearest_distances(&centroids, &gt)
            .iter()
            .filter(|&&d| d > 0.1)
            .count();
        assert_eq!(far, 0);
        assert_eq!(kept.colors.is_some(), mesh.colors.is_some());
    }
    // A view that is not a frame of the dataset is an error naming it.
    let bad = [(ds.len() + 3, Pose::IDENTITY)];
    let e = cull_to_observed(&mesh, None, ds.as_ref(), &bad, &c, 1).unwrap_err();
    assert!(format!("{e:#}").contains("culling view 23"), "{e:#}");
}
