//! Serialising a trained map and restoring it into a fresh model is bit-exact,
//! for the f32 model and for its fixed-point section.

mod common;
#[path = "common/room.rs"]
mod room;
#[path = "common/trained.rs"]
mod trained;

use qqslam_core::fixed_map::{to_q16, FixedSceneMap, FixedScratch};
use qqslam_core::persist::{self, PersistError};
use qqslam_core::scene::{ChunkScratch, SceneModel};
use qqslam_core::tsdf::TsdfData;
use qqslam_core::Arena;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn tsdf_bytes(m: &SceneModel<'_>) -> (Vec<i32>, Vec<u16>, Vec<i16>) {
    match m.tsdf().data() {
        TsdfData::Fixed { sum, count, value } => (sum.to_vec(), count.to_vec(), value.to_vec()),
        TsdfData::F32 { .. } => panic!("the test configuration uses fixed TSDF storage"),
    }
}

#[test]
fn round_trip_is_bit_exact() {
    let frames = 3;
    let slam = trained::trained(30, frames);
    let src = slam.model();
    let cfg = *src.config();
    let mut fbuf = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut fixed = FixedSceneMap::new(cfg, &mut Arena::new(&mut fbuf)).unwrap();
    fixed.export(src).unwrap();

    let len = persist::serialized_len(src, Some(&fixed));
    let mut buf = vec![0u8; len];
    assert_eq!(
        persist::serialize(src, Some(&fixed), &mut buf[..len - 1]),
        Err(PersistError::BufferTooSmall {
            needed: len,
            got: len - 1
        })
    );
    assert_eq!(persist::serialize(src, Some(&fixed), &mut buf), Ok(len));
    let info = persist::inspect(&buf).unwrap();
    assert!(info.has_fixed && info.total_len == len);
    assert_eq!(persist::read_config(&buf), Ok(cfg));

    // A fresh model of the same configuration differs from the trained one...
    let mut mbuf = vec![0u8; SceneModel::plan(&cfg).unwrap().bytes()];
    let mut dst = SceneModel::new(cfg, &mut Arena::new(&mut mbuf)).unwrap();
    assert_ne!(bits(dst.sdf_params()), bits(src.sdf_params()));
    assert_ne!(tsdf_bytes(&dst), tsdf_bytes(src));
    // ...and equals it bit for bit after the restore.
    persist::restore(&buf, &mut dst).unwrap();
    assert_eq!(bits(dst.sdf_params()), bits(src.sdf_params()));
    assert_eq!(bits(dst.rgb_params()), bits(src.rgb_params()));
    assert_eq!(
        bits(dst.encoder().grid().table()),
        bits(src.encoder().grid().table())
    );
    assert_eq!(
        bits(dst.encoder().codebook().codes()),
        bits(src.encoder().codebook().codes())
    );
    assert_eq!(
        dst.encoder().codebook().usage(),
        src.encoder().codebook().usage()
    );
    assert_eq!(tsdf_bytes(&dst), tsdf_bytes(src));

    // SDF and colour queries agree bitwise.
    let n = cfg.chunk_points();
    let pts = trained::near_surface_points(n, frames, 0.1, 3);
    let mut cbuf = vec![0u8; ChunkScratch::plan(&cfg).unwrap().bytes()];
    let mut chunk = ChunkScratch::new(&cfg, &mut Arena::new(&mut cbuf)).unwrap();
    let (mut s1, mut s2) = (vec![0.0f32; n], vec![0.0f32; n]);
    let (mut c1, mut c2) = (vec![0.0f32; 3 * n], vec![0.0f32; 3 * n]);
    src.query(&pts, n, &mut chunk, &mut s1, Some(&mut c1))
        .unwrap();
    dst.query(&pts, n, &mut chunk, &mut s2, Some(&mut c2))
        .unwrap();
    assert_eq!(bits(&s1), bits(&s2));
    assert_eq!(bits(&c1), bits(&c2));

    // The fixed-point section restores into a fresh fixed map, equal in every
    // tensor and parameter, with equal integer queries.
    let mut gbuf = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut fixed2 = FixedSceneMap::new(cfg, &mut Arena::new(&mut gbuf)).unwrap();
    assert_ne!(fixed2.weights(), fixed.weights());
    persist::restore_fixed(&buf, &mut fixed2).unwrap();
    assert_eq!(fixed2.params(), fixed.params());
    assert_eq!(fixed2.table(), fixed.table());
    assert_eq!(fixed2.codes(), fixed.codes());
    assert_eq!(fixed2.tsdf(), fixed.tsdf());
    assert_eq!(fixed2.weights(), fixed.weights());
    let q: Vec<i32> = pts.iter().map(|&x| to_q16(x)).collect();
    let mut xbuf = vec![0u8; FixedScratch::plan(&cfg, n).bytes()];
    let mut xs = FixedScratch::new(&cfg, n, &mut Arena::new(&mut xbuf)).unwrap();
    let (mut q1, mut q2) = (vec![0i32; n], vec![0i32; n]);
    let (mut r1, mut r2) = (vec![0i16; 3 * n], vec![0i16; 3 * n]);
    fixed.query(&q, n, &mut xs, &mut q1, Some(&mut r1)).unwrap();
    fixed2
        .query(&q, n, &mut xs, &mut q2, Some(&mut r2))
        .unwrap();
    assert_eq!((q1, r1), (q2, r2));

    // A map without the fixed section: restore works, restore_fixed says so.
    let len0 = persist::serialized_len(src, None);
    let mut buf0 = vec![0u8; len0];
    persist::serialize(src, None, &mut buf0).unwrap();
    assert!(!persist::inspect(&buf0).unwrap().has_fixed);
    persist::restore(&buf0, &mut dst).unwrap();
    assert_eq!(
        persist::restore_fixed(&buf0, &mut fixed2),
        Err(PersistError::MissingSection {
            kind: persist::section::FIXED_MAP_V2
        })
    );

    // Another configuration: refused by fingerprint, with nothing written.
    let mut other = cfg;
    other.sdf_hidden = 16;
    let mut obuf = vec![0u8; SceneModel::plan(&other).unwrap().bytes()];
    let mut om = SceneModel::new(other, &mut Arena::new(&mut obuf)).unwrap();
    let before = bits(om.sdf_params());
    assert!(matches!(
        persist::restore(&buf, &mut om),
        Err(PersistError::WrongFingerprint { .. })
    ));
    assert_eq!(bits(om.sdf_params()), before);
    // Execution settings may differ.
    let mut exec = cfg;
    exec.chunk_rays = 5;
    exec.seed = 77;
    let mut ebuf = vec![0u8; SceneModel::plan(&exec).unwrap().bytes()];
    let mut em = SceneModel::new(exec, &mut Arena::new(&mut ebuf)).unwrap();
    persist::restore(&buf, &mut em).unwrap();
    assert_eq!(bits(em.sdf_params()), bits(src.sdf_params()));
}
