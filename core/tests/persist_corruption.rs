//! Stable stand-in for the cargo-fuzz targets in `fuzz/`: many thousands of
//! deterministic bit flips, byte overwrites, truncations, extensions, header
//! edits and random buffers through `restore` and `restore_fixed`. Each must
//! return (never panic); every buffer whose bytes differ from the valid one
//! must be rejected (the CRC-32 detects every error burst up to 32 bits, and
//! every edit here is one burst or a length change); and a rejected restore
//! must leave the target exactly as it was.

mod common;

use common::TestRng;
use qqslam_core::encoding::{HashGridConfig, QueryConfig, SceneBound};
use qqslam_core::fixed_map::FixedSceneMap;
use qqslam_core::persist::{self, PersistError};
use qqslam_core::scene::{SceneConfig, SceneModel};
use qqslam_core::tsdf::TsdfConfig;
use qqslam_core::Arena;

fn small_config(seed: u64) -> SceneConfig {
    let bound = SceneBound::new([-1.0; 3], [1.0; 3]);
    let mut q = QueryConfig::for_bound(bound, 0.25);
    q.grid = HashGridConfig::with_finest(4, 8, 4, 8.0);
    q.codebook.dim = 8;
    q.codebook.codes = 16;
    q.tsdf_volume = TsdfConfig {
        resolution: 8,
        ..TsdfConfig::default()
    };
    q.seed = seed;
    SceneConfig {
        query: q,
        sdf_hidden: 8,
        rgb_hidden: 8,
        seed,
        ..SceneConfig::default()
    }
}

/// Serialises `m` (+ `f`) into `out` (resized).
fn snapshot(m: &SceneModel<'_>, f: &FixedSceneMap<'_>, out: &mut Vec<u8>) {
    out.resize(persist::serialized_len(m, Some(f)), 0);
    persist::serialize(m, Some(f), out).unwrap();
}

#[test]
fn corrupted_and_random_buffers_are_rejected_without_side_effects() {
    // Source: seed 1; target: same shapes, seed 2 (so a successful restore would show).
    let src_cfg = small_config(1);
    let mut sb = vec![0u8; SceneModel::plan(&src_cfg).unwrap().bytes()];
    let src = SceneModel::new(src_cfg, &mut Arena::new(&mut sb)).unwrap();
    let mut sfb = vec![0u8; FixedSceneMap::plan(&src_cfg).unwrap().bytes()];
    let mut sfix = FixedSceneMap::new(src_cfg, &mut Arena::new(&mut sfb)).unwrap();
    sfix.export(&src).unwrap();
    let mut valid = Vec::new();
    snapshot(&src, &sfix, &mut valid);

    let dst_cfg = small_config(2);
    let mut db = vec![0u8; SceneModel::plan(&dst_cfg).unwrap().bytes()];
    let mut dst = SceneModel::new(dst_cfg, &mut Arena::new(&mut db)).unwrap();
    let mut dfb = vec![0u8; FixedSceneMap::plan(&dst_cfg).unwrap().bytes()];
    let mut dfix = FixedSceneMap::new(dst_cfg, &mut Arena::new(&mut dfb)).unwrap();
    dfix.export(&dst).unwrap();
    let mut before = Vec::new();
    snapshot(&dst, &dfix, &mut before);
    assert_ne!(before, valid);
    eprintln!("valid buffer: {} bytes", valid.len());

    let mut now = Vec::new();
    let mut rng = TestRng::new(0xF022);
    let mut rejected = 0usize;
    let mut check =
        |buf: &[u8], must_fail: bool, dst: &mut SceneModel<'_>, dfix: &mut FixedSceneMap<'_>| {
            let a = persist::restore(buf, dst);
            let b = persist::restore_fixed(buf, dfix);
            if must_fail {
                assert!(
                    a.is_err() && b.is_err(),
                    "accepted a corrupted buffer: {a:?} {b:?}"
                );
            }
            snapshot(dst, dfix, &mut now);
            if let (Err(ea), Err(_)) = (&a, &b) {
                rejected += 1;
                assert!(now == before, "a rejected restore changed the target");
                // Errors are displayable.
                assert!(!ea.to_string().is_empty());
            } else if now != before {
                // One restore legitimately succeeded (phase 5): put the target back
                // (same fingerprint: the seeds are not part of it).
                persist::restore(&before, dst).unwrap();
                persist::restore_fixed(&before, dfix).unwrap();
            }
        };

    let n = valid.len();
    let mut buf = valid.clone();
    // 1. Single bit flips anywhere (every one changes the bytes: must fail).
    for _ in 0..6000 {
        let i = (rng.next_u64() % (8 * n as u64)) as usize;
        buf[i / 8] ^= 1 << (i % 8);
        check(&buf, true, &mut dst, &mut dfix);
        buf[i / 8] ^= 1 << (i % 8);
    }
    // 2. Overwrite 1..=4 consecutive bytes with different random values (one
    //    burst of at most 32 bits: CRC-32 detects all of them).
    for _ in 0..3000 {
        let len = 1 + (rng.next_u64() % 4) as usize;
        let at = (rng.next_u64() % (n - len) as u64) as usize;
        for k in 0..len {
            let r = (rng.next_u64() % 255) as u8 + 1;
            buf[at + k] ^= r; // never zero: the byte changes
        }
        check(&buf, true, &mut dst, &mut dfix);
        buf[at..at + len].copy_from_slice(&valid[at..at + len]);
    }
    // 3. Truncations: every length in the header and table region, then random.
    for len in (0..512.min(n)).chain((0..2000).map(|_| (rng.next_u64() % n as u64) as usize)) {
        check(&valid[..len], true, &mut dst, &mut dfix);
    }
    // 4. Extensions.
    for extra in 1..64 {
        let mut b = valid.clone();
        b.extend((0..extra).map(|_| rng.next_u64() as u8));
        check(&b, true, &mut dst, &mut dfix);
    }
    // 5. Header and table edits with the checksum recomputed (the structural
    //    checks, not the CRC, must catch or tolerate them). Edits of section kinds
    //    may leave a valid buffer for one of the two restores (unknown sections
    //    are skipped), so only "no panic, no partial write" is required here.
    let table_end = persist::HEADER_LEN + 8 * persist::ENTRY_LEN;
    for _ in 0..3000 {
        let mut b = valid.clone();
        let i = (rng.next_u64() % table_end as u64) as usize;
        b[i] ^= (rng.next_u64() % 255) as u8 + 1;
        let crc = crc32(&b[..n - 4]);
        b[n - 4..].copy_from_slice(&crc.to_le_bytes());
        let must_fail =
            !(i >= persist::HEADER_LEN && (i - persist::HEADER_LEN) % persist::ENTRY_LEN < 4);
        check(&b, must_fail, &mut dst, &mut dfix);
    }
    // 6. Pure random buffers, with and without a valid-looking header.
    for k in 0..3000 {
        let len = (rng.next_u64() % 4096) as usize;
        let mut b: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
        if k % 2 == 0 && len >= 32 {
            b[..32].copy_from_slice(&valid[..32]);
            b[24..32].copy_from_slice(&(len as u64).to_le_bytes());
        }
        check(&b, true, &mut dst, &mut dfix);
    }
    eprintln!("{rejected} corrupted buffers rejected");
    assert!(rejected > 16_000);

    // The distinct errors.
    let mut b = valid.clone();
    b[0] ^= 1;
    assert_eq!(persist::restore(&b, &mut dst), Err(PersistError::BadMagic));
    let mut b = valid.clone();
    b[8] = 2;
    assert_eq!(
        persist::restore(&b, &mut dst),
        Err(PersistError::UnsupportedVersion(2))
    );
    assert_eq!(
        persist::restore(&valid[..n - 1], &mut dst),
        Err(PersistError::Truncated)
    );
    let mut b = valid.clone();
    b.push(0);
    assert_eq!(
        persist::restore(&b, &mut dst),
        Err(PersistError::TrailingData)
    );
    let mut b = valid.clone();
    b[n / 2] ^= 4;
    assert_eq!(
        persist::restore(&b, &mut dst),
        Err(PersistError::BadChecksum)
    );
    let mut b = valid.clone();
    b[persist::HEADER_LEN + 4] = 1; // a reserved field
    let crc = crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&crc.to_le_bytes());
    assert_eq!(
        persist::restore(&b, &mut dst),
        Err(PersistError::BadSectionTable)
    );

    // And the valid buffer restores (so the checks above reject for a reason).
    persist::restore(&valid, &mut dst).unwrap();
    persist::restore_fixed(&valid, &mut dfix).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(dst.sdf_params()), bits(src.sdf_params()));
    assert_eq!(
        bits(dst.encoder().grid().table()),
        bits(src.encoder().grid().table())
    );
    assert_eq!(dfix.weights(), sfix.weights());
    assert_eq!(dfix.table(), sfix.table());
}

/// The CRC-32 of the format (zlib's), for re-signing edited buffers.
fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    c ^ 0xFFFF_FFFF
}
