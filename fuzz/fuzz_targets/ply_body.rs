//! Arbitrary bytes as a PLY file into `parse_ply` (what `read_ply` runs on a
//! file's bytes), and an accepted mesh on through what `qqslam eval` does with
//! it: surface samples, then accuracy and completion against a second set.

use qqslam::eval::mesh_metrics::mesh_metrics;
use qqslam::mesh::ply::{parse_ply, write_ply_to, PlyFormat};
use std::path::Path;

pub fn run(data: &[u8]) {
    let Ok(mesh) = parse_ply(data, Path::new("mesh.ply")) else {
        return;
    };
    assert!(
        mesh.vertices.iter().all(|v| v.is_finite()),
        "an accepted mesh has finite vertices"
    );
    let n = mesh.vertices.len();
    assert!(
        mesh.faces.iter().flatten().all(|&i| (i as usize) < n),
        "an accepted mesh's faces index its vertices"
    );
    let samples = if mesh.faces.is_empty() {
        mesh.vertices.clone()
    } else {
        mesh.sample_surface(64, 1)
    };
    let reference = mesh.vertices.get(..n.min(64)).unwrap_or_default();
    if !samples.is_empty() && !reference.is_empty() {
        let _ = mesh_metrics(&samples, reference, 0.05);
    }
    let _ = mesh.area();
    // What qqslam writes, it reads back.
    for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
        let mut bytes = Vec::new();
        write_ply_to(&mut bytes, &mesh, format).expect("writing into a Vec");
        let again = parse_ply(&bytes, Path::new("written.ply"));
        assert!(
            again.is_ok(),
            "written {format:?} PLY reads back: {again:?}"
        );
    }
}
