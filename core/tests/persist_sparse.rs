//! The run-length coded TSDF of format version 2: far smaller than the dense
//! volume when most of it is unobserved, bit-exact for every state (fully
//! observed, averages that are not the derived ones, f32 storage), and version
//! 1 files (dense TSDF) still restore.

mod common;
#[path = "common/fused.rs"]
mod fused;

use common::TestRng;
use qqslam_core::encoding::{HashGridConfig, QueryConfig, SceneBound};
use qqslam_core::fixed_map::FixedSceneMap;
use qqslam_core::persist::{self, section};
use qqslam_core::scene::{SceneConfig, SceneModel};
use qqslam_core::tsdf::{TsdfConfig, TsdfData, TsdfDataMut, TsdfStorage};
use qqslam_core::Arena;

/// A map written by format version 1 (commit 181d9de): the model of
/// `data/README.md`, with three frames fused and its fixed-point map.
const V1: &[u8] = include_bytes!("data/map-v1.qqm");

fn config(resolution: u32, storage: TsdfStorage) -> SceneConfig {
    let bound = SceneBound::new([-1.0; 3], [1.0; 3]);
    let mut q = QueryConfig::for_bound(bound, 0.25);
    q.grid = HashGridConfig::with_finest(4, 8, 4, 8.0);
    q.codebook.dim = 8;
    q.codebook.codes = 16;
    q.tsdf_volume = TsdfConfig {
        resolution,
        storage,
        ..TsdfConfig::default()
    };
    SceneConfig {
        query: q,
        sdf_hidden: 8,
        rgb_hidden: 8,
        ..SceneConfig::default()
    }
}

/// Kind, offset and length of every section of a valid buffer.
fn sections(buf: &[u8]) -> Vec<(u32, usize, usize)> {
    let u32_at = |i: usize| u32::from_le_bytes(buf[i..i + 4].try_into().unwrap());
    let u64_at = |i: usize| u64::from_le_bytes(buf[i..i + 8].try_into().unwrap()) as usize;
    (0..u32_at(12) as usize)
        .map(|s| {
            let e = persist::HEADER_LEN + s * persist::ENTRY_LEN;
            (u32_at(e), u64_at(e + 8), u64_at(e + 16))
        })
        .collect()
}

fn section_len(buf: &[u8], kind: u32) -> usize {
    sections(buf)
        .iter()
        .find(|s| s.0 == kind)
        .map(|s| s.2)
        .unwrap_or_else(|| panic!("no section {kind}"))
}

/// Every byte of a model's state: parameters, hash table, codes, usage, TSDF.
fn state(m: &SceneModel<'_>) -> Vec<u8> {
    let mut v = Vec::new();
    let enc = m.encoder();
    for a in [
        m.sdf_params(),
        m.rgb_params(),
        enc.grid().table(),
        enc.codebook().codes(),
    ] {
        v.extend(a.iter().flat_map(|x| x.to_bits().to_le_bytes()));
    }
    v.extend(enc.codebook().usage().iter().flat_map(|x| x.to_le_bytes()));
    match m.tsdf().data() {
        TsdfData::Fixed { sum, count, value } => {
            v.extend(sum.iter().flat_map(|x| x.to_le_bytes()));
            v.extend(count.iter().flat_map(|x| x.to_le_bytes()));
            v.extend(value.iter().flat_map(|x| x.to_le_bytes()));
        }
        TsdfData::F32 { sum, count } => {
            v.extend(sum.iter().flat_map(|x| x.to_bits().to_le_bytes()));
            v.extend(count.iter().flat_map(|x| x.to_bits().to_le_bytes()));
        }
    }
    v
}

fn fixed_state(f: &FixedSceneMap<'_>) -> Vec<u8> {
    let mut v = format!("{:?}", f.params()).into_bytes();
    for a in [f.table(), f.codes(), f.tsdf(), f.weights()] {
        v.extend(a.iter().flat_map(|x| x.to_le_bytes()));
    }
    v
}

fn serialize(m: &SceneModel<'_>, f: Option<&FixedSceneMap<'_>>) -> Vec<u8> {
    let mut buf = vec![0u8; persist::serialized_len(m, f)];
    assert_eq!(persist::serialize(m, f, &mut buf), Ok(buf.len()));
    buf
}

/// Serialises `m` (and its exported fixed map), restores both into fresh
/// targets of another seed and checks every byte; returns the buffer.
fn round_trip(m: &SceneModel<'_>) -> Vec<u8> {
    let cfg = *m.config();
    let mut fb = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut f = FixedSceneMap::new(cfg, &mut Arena::new(&mut fb)).unwrap();
    f.export(m).unwrap();
    let buf = serialize(m, Some(&f));
    let mut other = cfg;
    other.seed ^= 0x55;
    other.query.seed ^= 0x55;
    let mut db = vec![0u8; SceneModel::plan(&other).unwrap().bytes()];
    let mut d = SceneModel::new(other, &mut Arena::new(&mut db)).unwrap();
    assert_ne!(state(&d), state(m));
    persist::restore(&buf, &mut d).unwrap();
    assert!(state(&d) == state(m), "restored model differs");
    let mut gb = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut g = FixedSceneMap::new(cfg, &mut Arena::new(&mut gb)).unwrap();
    persist::restore_fixed(&buf, &mut g).unwrap();
    assert_eq!(g.params(), f.params());
    assert!(g.table() == f.table(), "table");
    assert!(g.codes() == f.codes(), "codes");
    assert!(g.tsdf() == f.tsdf(), "tsdf");
    assert!(g.weights() == f.weights(), "weights");
    // Serialising the restored model gives the same bytes (but for the
    // configuration's seeds, and so the checksum).
    let again = serialize(&d, Some(&g));
    let (_, off, len) = sections(&buf)[0];
    let n = buf.len();
    assert_eq!(again.len(), n);
    assert!(again[..off] == buf[..off] && again[off + len..n - 4] == buf[off + len..n - 4]);
    buf
}

/// `round(sum / count)`, ties away from zero: the average fusion stores.
fn average(sum: i32, count: u16) -> i16 {
    let (s, c) = (i64::from(sum), i64::from(count));
    let q = if s >= 0 {
        (2 * s + c) / (2 * c)
    } else {
        -((-2 * s + c) / (2 * c))
    };
    q.clamp(-32_767, 32_767) as i16
}

#[test]
fn sparse_tsdf_is_small_when_mostly_empty_and_exact_when_fully_observed() {
    let res = 40u32;
    let n = (res * res * res) as usize;
    let cfg = config(res, TsdfStorage::Fixed);
    let mut mb = vec![0u8; SceneModel::plan(&cfg).unwrap().bytes()];
    let mut m = SceneModel::new(cfg, &mut Arena::new(&mut mb)).unwrap();

    // Nothing fused: a few bytes for the whole volume, and the fixed map's TSDF
    // points at the model's.
    let buf = round_trip(&m);
    assert!(section_len(&buf, section::TSDF_FIXED_RLE) < 40);
    let empty_fixed = section_len(&buf, section::FIXED_MAP_V2);

    // Two frames of a wall: mostly empty, much smaller than dense.
    fused::fuse_wall(m.tsdf_mut(), 2);
    let observed = match m.tsdf().data() {
        TsdfData::Fixed { count, .. } => count.iter().filter(|&&c| c > 0).count(),
        TsdfData::F32 { .. } => unreachable!(),
    };
    assert!(observed > n / 20 && observed < n / 2, "{observed} of {n}");
    let buf = round_trip(&m);
    let rle = section_len(&buf, section::TSDF_FIXED_RLE);
    eprintln!(
        "wall: {observed} of {n} vertices observed, {rle} bytes (dense {})",
        8 * n
    );
    // Under 4 bytes per observed vertex (dense: 8 per vertex, observed or not).
    assert!(rle < 4 * observed, "{rle} bytes");
    assert_eq!(section_len(&buf, section::FIXED_MAP_V2), empty_fixed);
    assert!(persist::inspect(&buf).unwrap().version == persist::VERSION);

    // Every vertex observed, random counts and sums with derived averages: exact.
    let mut rng = TestRng::new(17);
    let TsdfDataMut::Fixed { sum, count, value } = m.tsdf_mut().data_mut() else {
        unreachable!()
    };
    for ((s, c), v) in sum.iter_mut().zip(count.iter_mut()).zip(value.iter_mut()) {
        *c = 1 + (rng.next_u64() % 300) as u16;
        *s = (rng.next_u64() % (65_535 * u64::from(*c))) as i32 - 32_767 * i32::from(*c);
        *v = average(*s, *c);
    }
    let buf = round_trip(&m);
    eprintln!(
        "random, derived averages: {} bytes",
        section_len(&buf, section::TSDF_FIXED_RLE)
    );
    // Averages that fusion would not have stored, extreme sums and counts: still
    // exact (the averages are then stored too).
    let TsdfDataMut::Fixed { sum, count, value } = m.tsdf_mut().data_mut() else {
        unreachable!()
    };
    let with_derived = section_len(&buf, section::TSDF_FIXED_RLE);
    for ((s, c), v) in sum.iter_mut().zip(count.iter_mut()).zip(value.iter_mut()) {
        let r = rng.next_u64();
        *s = r as i32;
        *c = (r >> 32) as u16;
        *v = (r >> 48) as i16;
    }
    sum[0] = i32::MIN;
    count[0] = u16::MAX;
    let buf = round_trip(&m);
    assert!(section_len(&buf, section::TSDF_FIXED_RLE) > with_derived);
}

#[test]
fn f32_storage_round_trips_exactly() {
    let res = 24u32;
    let n = (res * res * res) as usize;
    let cfg = config(res, TsdfStorage::F32);
    let mut mb = vec![0u8; SceneModel::plan(&cfg).unwrap().bytes()];
    let mut m = SceneModel::new(cfg, &mut Arena::new(&mut mb)).unwrap();
    fused::fuse_wall(m.tsdf_mut(), 3);
    let buf = round_trip(&m);
    let rle = section_len(&buf, section::TSDF_F32_RLE);
    assert!(rle < 8 * n / 2, "{rle} bytes");
    // The fixed map's TSDF is stored (f32 averages are rounded on export), and
    // smaller than dense too.
    let fixed_dense = 2 * n;
    let mut fb = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let f = FixedSceneMap::new(cfg, &mut Arena::new(&mut fb)).unwrap();
    let empty = section_len(&serialize(&m, Some(&f)), section::FIXED_MAP_V2);
    let stored = section_len(&buf, section::FIXED_MAP_V2) - empty;
    eprintln!("f32: {rle} bytes, fixed map's TSDF {stored} (dense {fixed_dense})");
    assert!(stored < fixed_dense / 2);
    // Arbitrary bit patterns (NaNs, infinities, negative counts).
    let mut rng = TestRng::new(3);
    let TsdfDataMut::F32 { sum, count } = m.tsdf_mut().data_mut() else {
        unreachable!()
    };
    for (s, c) in sum.iter_mut().zip(count.iter_mut()) {
        let r = rng.next_u64();
        *s = f32::from_bits(r as u32);
        *c = f32::from_bits((r >> 32) as u32);
    }
    count[1] = f32::from_bits(0x7FC0_1234);
    sum[2] = f32::NEG_INFINITY;
    // The fixed-point export refuses nothing here (it reads the TSDF's rounded
    // averages), so the whole file round-trips.
    round_trip(&m);
}

#[test]
fn version_1_files_still_restore() {
    assert_eq!(persist::inspect(V1).unwrap().version, 1);
    let cfg = persist::read_config(V1).unwrap();
    let n = cfg.query.tsdf_volume.voxel_count();
    let mut mb = vec![0u8; SceneModel::plan(&cfg).unwrap().bytes()];
    let mut m = SceneModel::new(cfg, &mut Arena::new(&mut mb)).unwrap();
    let fresh = state(&m);
    persist::restore(V1, &mut m).unwrap();
    // Against the file's own dense bytes: sections 2..6 and 8 in file order
    // are exactly what `state` lists.
    let mut want = Vec::new();
    for kind in [2, 3, 4, 5, 6, section::TSDF_FIXED] {
        let (_, off, len) = *sections(V1).iter().find(|s| s.0 == kind).unwrap();
        want.extend_from_slice(&V1[off..off + len]);
    }
    assert!(state(&m) == want && want != fresh);
    let mut fb = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut f = FixedSceneMap::new(cfg, &mut Arena::new(&mut fb)).unwrap();
    persist::restore_fixed(V1, &mut f).unwrap();
    // The fixed map's dense TSDF sits after its parameters, table and codes.
    let (_, off, _) = *sections(V1)
        .iter()
        .find(|s| s.0 == section::FIXED_MAP)
        .unwrap();
    let at = off + 4 * 24 * 2 + 4 * 9 + 7 * 8 + 2 * (f.table().len() + f.codes().len());
    let tsdf: Vec<i16> = V1[at..at + 2 * n]
        .chunks_exact(2)
        .map(|b| i16::from_le_bytes([b[0], b[1]]))
        .collect();
    assert_eq!(f.tsdf(), &tsdf[..]);
    assert!(tsdf.iter().any(|&v| v != 32_767));
    // Written again as version 2: smaller, and the same map.
    let v2 = round_trip(&m);
    assert!(v2.len() < V1.len());
    let mut gb = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut g = FixedSceneMap::new(cfg, &mut Arena::new(&mut gb)).unwrap();
    persist::restore_fixed(&v2, &mut g).unwrap();
    assert!(fixed_state(&g) == fixed_state(&f));
}
