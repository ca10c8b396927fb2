//! Marching cubes of the generator's analytic scene against the generator's
//! exact surface samples, and PLY output read back by a third-party parser.

use glam::Vec3;
use qqslam::eval::mesh_metrics::mesh_metrics;
use qqslam::io::Overwrite;
use qqslam::mesh::marching_cubes::{marching_cubes, McParams};
use qqslam::mesh::ply::{read_ply, write_ply, PlyFormat};
use qqslam::synth::scene::Scene;
use qqslam::synth::write::gt_mesh;

#[test]
fn analytic_scene_mesh_matches_the_surface() {
    let scene = Scene::room();
    let voxel = 0.04;
    let mesh = gt_mesh(&scene, voxel);
    let gt = scene.surface_samples(200_000, 7);
    let rec = mesh.sample_surface(200_000, 8);
    let m = mesh_metrics(&rec, &gt, 0.05);
    println!(
        "voxel {voxel}: {} faces, accuracy {:.5} m ({:.3} voxel), completion {:.5} m, ratio {:.4}",
        mesh.faces.len(),
        m.accuracy,
        m.accuracy / voxel as f64,
        m.completion,
        m.completion_ratio
    );
    assert!(m.completion_ratio > 0.99, "{m:?}");
    assert!(m.accuracy < 0.5 * voxel as f64, "{m:?}");
    // Vertices lie on the analytic surface up to the interpolation error.
    let mean_sdf: f64 = mesh
        .vertices
        .iter()
        .map(|&p| scene.sdf(p).abs() as f64)
        .sum::<f64>()
        / mesh.vertices.len() as f64;
    println!(
        "mean |sdf| at the {} vertices: {mean_sdf:.6} m",
        mesh.vertices.len()
    );
    assert!(
        mean_sdf < 0.1 * voxel as f64,
        "mean |sdf| at vertices {mean_sdf}"
    );
    assert!(mesh
        .colors
        .as_ref()
        .is_some_and(|c| c.len() == mesh.vertices.len()));
}

#[test]
fn a_wrong_surface_fails_the_same_check() {
    // The metric can fail: the surface offset by one voxel is rejected.
    let scene = Scene::room();
    let voxel = 0.04;
    let params = McParams {
        min: scene.bound_min - Vec3::splat(0.1),
        max: scene.bound_max + Vec3::splat(0.1),
        voxel,
        chunk: 16,
    };
    let mesh = marching_cubes(|p| scene.sdf(p) - voxel, &params, |_, _| {});
    let m = mesh_metrics(
        &mesh.sample_surface(50_000, 1),
        &scene.surface_samples(50_000, 2),
        0.05,
    );
    assert!(m.accuracy > 0.5 * voxel as f64, "{m:?}");
}

#[test]
fn chunking_does_not_change_the_mesh() {
    let f = |p: Vec3| (p - Vec3::new(0.1, 0.0, -0.05)).length() - 0.3;
    let mk = |chunk| McParams {
        min: Vec3::splat(-0.5),
        max: Vec3::splat(0.5),
        voxel: 0.05,
        chunk,
    };
    let a = marching_cubes(f, &mk(4), |_, _| {});
    let b = marching_cubes(f, &mk(64), |_, _| {});
    let c = qqslam::mesh::marching_cubes::marching_cubes_par(f, &mk(5), |_, _| {});
    assert!((a.area() - c.area()).abs() < 1e-9);
    assert_eq!(a.faces.len(), b.faces.len());
    assert_eq!(a.vertices.len(), b.vertices.len());
    let area = |m: &qqslam::mesh::Mesh| m.area();
    assert!((area(&a) - area(&b)).abs() < 1e-9);
}

#[test]
fn ply_files_open_in_a_third_party_reader() {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};
    let scene = Scene::room();
    let mut mesh = gt_mesh(&scene, 0.2);
    mesh.colorize(|p| scene.color(p));
    let dir = tempfile::tempdir().unwrap();
    for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
        let path = dir.path().join(format!("{format:?}.ply"));
        write_ply(&path, &mesh, format, Overwrite(false)).unwrap();
        let mut f = std::io::BufReader::new(std::fs::File::open(&path).unwrap());
        let ply = Parser::<DefaultElement>::new().read_ply(&mut f).unwrap();
        let verts = &ply.payload["vertex"];
        let faces = &ply.payload["face"];
        assert_eq!(verts.len(), mesh.vertices.len());
        assert_eq!(faces.len(), mesh.faces.len());
        for i in [0, verts.len() / 2, verts.len() - 1] {
            let Property::Float(x) = verts[i]["x"] else {
                panic!("x not float")
            };
            let Property::UChar(g) = verts[i]["green"] else {
                panic!("green not uchar")
            };
            assert!((x - mesh.vertices[i].x).abs() < 1e-5);
            assert_eq!(g, mesh.colors.as_ref().unwrap()[i][1]);
        }
        let Property::ListInt(ref idx) = faces[3]["vertex_indices"] else {
            panic!("faces")
        };
        assert_eq!(
            idx.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            mesh.faces[3].to_vec()
        );
        // Our own reader (built on the same parser) round-trips too.
        let back = read_ply(&path).unwrap();
        assert_eq!(back.faces, mesh.faces);
        assert_eq!(back.colors, mesh.colors);
        // Existing outputs are not overwritten without force.
        let e = write_ply(&path, &mesh, format, Overwrite(false)).unwrap_err();
        assert!(e.to_string().contains("--force"), "{e}");
    }
}
