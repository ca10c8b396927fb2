//! PLY output (binary little-endian or ASCII) of meshes and point clouds, and PLY
//! input through the third-party `ply-rs-bw` parser (any encoding, float or
//! double coordinates, optional uchar colours, int/uint face lists).

use super::Mesh;
use crate::error::{Error, Result};
use crate::io::{write_atomic, Overwrite};
use glam::Vec3;
use std::io::Write;
use std::path::Path;

/// PLY encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PlyFormat {
    /// `binary_little_endian 1.0` (compact, default).
    #[default]
    BinaryLittleEndian,
    /// `ascii 1.0` (human-readable).
    Ascii,
}

/// Serialises `mesh` (faces may be empty: a point cloud) into `w`.
pub fn write_ply_to(w: &mut dyn Write, mesh: &Mesh, format: PlyFormat) -> std::io::Result<()> {
    let enc = match format {
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::Ascii => "ascii",
    };
    let colors = mesh
        .colors
        .as_ref()
        .filter(|c| c.len() == mesh.vertices.len());
    let mut h = format!(
        "ply\nformat {enc} 1.0\ncomment written by qqslam\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        mesh.vertices.len()
    );
    if colors.is_some() {
        h.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if !mesh.faces.is_empty() {
        h.push_str(&format!(
            "element face {}\nproperty list uchar int vertex_indices\n",
            mesh.faces.len()
        ));
    }
    h.push_str("end_header\n");
    w.write_all(h.as_bytes())?;
    match format {
        PlyFormat::BinaryLittleEndian => {
            for (i, v) in mesh.vertices.iter().enumerate() {
                for c in v.to_array() {
                    w.write_all(&c.to_le_bytes())?;
                }
                if let Some(c) = colors {
                    w.write_all(&c[i])?;
                }
            }
            for f in &mesh.faces {
                w.write_all(&[3u8])?;
                for &i in f {
                    w.write_all(&(i as i32).to_le_bytes())?;
                }
            }
        }
        PlyFormat::Ascii => {
            for (i, v) in mesh.vertices.iter().enumerate() {
                write!(w, "{} {} {}", v.x, v.y, v.z)?;
                if let Some(c) = colors {
                    write!(w, " {} {} {}", c[i][0], c[i][1], c[i][2])?;
                }
                writeln!(w)?;
            }
            for f in &mesh.faces {
                writeln!(w, "3 {} {} {}", f[0], f[1], f[2])?;
            }
        }
    }
    Ok(())
}

/// Writes `mesh` to `path` atomically.
pub fn write_ply(path: &Path, mesh: &Mesh, format: PlyFormat, overwrite: Overwrite) -> Result<()> {
    write_atomic(path, overwrite, |w| write_ply_to(w, mesh, format))
}

/// Writes a point cloud to `path` atomically.
pub fn write_points(
    path: &Path,
    points: &[Vec3],
    format: PlyFormat,
    overwrite: Overwrite,
) -> Result<()> {
    let m = Mesh {
        vertices: points.to_vec(),
        ..Default::default()
    };
    write_ply(path, &m, format, overwrite)
}

/// Reads a PLY mesh or point cloud.
pub fn read_ply(path: &Path) -> Result<Mesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply(&bytes, path)
}

/// A PLY mesh or point cloud from the bytes of the file `path` (as [`read_ply`]);
/// errors name `path`.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<Mesh> {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};
    let parser = Parser::<DefaultElement>::new();
    // The parser reads records of an element without properties without
    // consuming a byte, so a huge declared count would grow memory until it
    // runs out. (A header it cannot read fails below with its own message.)
    if let Ok(header) = parser.read_ply_header(&mut &bytes[..]) {
        if let Some(e) = header
            .elements
            .values()
            .find(|e| e.properties.is_empty() && e.count > 0)
        {
            return Err(Error::dataset(
                path,
                format!(
                    "not a readable PLY file: element `{}` declares {} records but no properties",
                    e.name, e.count
                ),
            ));
        }
    }
    let mut r = bytes;
    let ply = parser
        .read_ply(&mut r)
        .map_err(|e| Error::dataset(path, format!("not a readable PLY file: {e}")))?;
    let num = |p: Option<&Property>| -> Option<f32> {
        match p? {
            Property::Float(x) => Some(*x),
            Property::Double(x) => Some(*x as f32),
            _ => None,
        }
    };
    let byte = |p: Option<&Property>| -> Option<u8> {
        match p? {
            Property::UChar(x) => Some(*x),
            _ => None,
        }
    };
    let mut mesh = Mesh::default();
    let verts = ply
        .payload
        .get("vertex")
        .ok_or_else(|| Error::dataset(path, "PLY has no `vertex` element"))?;
    let mut colors = Vec::new();
    for (i, v) in verts.iter().enumerate() {
        let p = (|| {
            Some(Vec3::new(
                num(v.get("x"))?,
                num(v.get("y"))?,
                num(v.get("z"))?,
            ))
        })()
        .ok_or_else(|| Error::dataset(path, format!("vertex {i}: no float x, y, z")))?;
        // A NaN breaks the nearest-neighbour search and an infinity every mean
        // distance: refuse them here, where the file and vertex are known.
        if let Some((axis, c)) = ["x", "y", "z"]
            .into_iter()
            .zip(p.to_array())
            .find(|(_, c)| !c.is_finite())
        {
            return Err(Error::dataset(
                path,
                format!("vertex {i}: {axis} = {c} is not a finite coordinate"),
            ));
        }
        mesh.vertices.push(p);
        if let (Some(r), Some(g), Some(b)) = (
            byte(v.get("red")),
            byte(v.get("green")),
            byte(v.get("blue")),
        ) {
            colors.push([r, g, b]);
        }
    }
    if colors.len() == mesh.vertices.len() && !colors.is_empty() {
        mesh.colors = Some(colors);
    }
    if let Some(faces) = ply.payload.get("face") {
        for (i, f) in faces.iter().enumerate() {
            let idx: Vec<i64> = match f.get("vertex_indices").or_else(|| f.get("vertex_index")) {
                Some(Property::ListInt(v)) => v.iter().map(|&x| x as i64).collect(),
                Some(Property::ListUInt(v)) => v.iter().map(|&x| x as i64).collect(),
                _ => {
                    return Err(Error::dataset(
                        path,
                        format!("face {i}: no vertex_indices list"),
                    ))
                }
            };
            if idx.len() < 3
                || idx
                    .iter()
                    .any(|&k| k < 0 || k as usize >= mesh.vertices.len())
            {
                return Err(Error::dataset(
                    path,
                    format!("face {i}: bad vertex indices"),
                ));
            }
            for k in 1..idx.len() - 1 {
                mesh.faces
                    .push([idx[0] as u32, idx[k] as u32, idx[k + 1] as u32]);
            }
        }
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Found by the `ply` fuzz target: the third-party parser ran out of memory
    /// on this header.
    #[test]
    fn element_without_properties_is_refused_at_once() {
        let bytes = b"ply\nformat binary_little_endian 1.0\nelement vTertex 5555555555555558\nend_header\n\0\x02";
        let e = parse_ply(bytes, Path::new("m.ply"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("m.ply") && e.contains("`vTertex`"), "{e}");
        assert!(
            e.contains("5555555555555558 records but no properties"),
            "{e}"
        );
        let empty = b"ply\nformat ascii 1.0\nelement vertex 0\nelement other 0\nend_header\n";
        assert!(parse_ply(empty, Path::new("e.ply")).is_ok());
    }
}
