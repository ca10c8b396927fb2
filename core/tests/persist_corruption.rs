//! Stable stand-in for the cargo-fuzz targets in `fuzz/`: many thousands of
//! deterministic bit flips, byte overwrites, truncations, extensions, header
//! edits and random buffers through `restore` and `restore_fixed`, for both
//! TSDF storages. Each must return (never panic); every buffer whose bytes
//! differ from the valid one must be rejected (the CRC-32 detects every error
//! burst up to 32 bits, and every edit here is one burst or a length change);
//! and a rejected restore must leave its target exactly as it was. Then the
//! run-length coded TSDF sections are truncated, extended and edited with the
//! checksum recomputed, so that their decoders, not the CRC, must refuse (or,
//! for edits inside a stream, may decode) them.

mod common;
#[path = "common/fused.rs"]
mod fused;

use common::TestRng;
use qqslam_core::encoding::{HashGridConfig, QueryConfig, SceneBound};
use qqslam_core::fixed_map::FixedSceneMap;
use qqslam_core::persist::{self, PersistError};
use qqslam_core::scene::{SceneConfig, SceneModel};
use qqslam_core::tsdf::{TsdfConfig, TsdfStorage};
use qqslam_core::Arena;
use std::cell::Cell;

fn small_config(seed: u64, storage: TsdfStorage) -> SceneConfig {
    let bound = SceneBound::new([-1.0; 3], [1.0; 3]);
    let mut q = QueryConfig::for_bound(bound, 0.25);
    q.grid = HashGridConfig::with_finest(4, 8, 4, 8.0);
    q.codebook.dim = 8;
    q.codebook.codes = 16;
    q.tsdf_volume = TsdfConfig {
        resolution: 12,
        storage,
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
fn snapshot(m: &SceneModel<'_>, f: Option<&FixedSceneMap<'_>>, out: &mut Vec<u8>) {
    out.resize(persist::serialized_len(m, f), 0);
    persist::serialize(m, f, out).unwrap();
}

/// Every tensor and parameter of a fixed map.
fn fixed_state(f: &FixedSceneMap<'_>) -> Vec<u8> {
    let mut v = format!("{:?}", f.params()).into_bytes();
    for a in [f.table(), f.codes(), f.tsdf(), f.weights()] {
        v.extend(a.iter().flat_map(|x| x.to_le_bytes()));
    }
    v
}

/// Offset and length of section `i` of a valid buffer.
fn section_at(buf: &[u8], i: usize) -> (u32, usize, usize) {
    let e = persist::HEADER_LEN + i * persist::ENTRY_LEN;
    let u64_at = |o: usize| u64::from_le_bytes(buf[o..o + 8].try_into().unwrap()) as usize;
    let kind = u32::from_le_bytes(buf[e..e + 4].try_into().unwrap());
    (kind, u64_at(e + 8), u64_at(e + 16))
}

/// Recomputes the trailing CRC-32.
fn resign(b: &mut [u8]) {
    let n = b.len();
    let crc = crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&crc.to_le_bytes());
}

/// `valid` with the payload of section `i` replaced by `payload`: the table's
/// offsets and lengths, the total length and the checksum follow, so only the
/// section's own checks can refuse it.
fn with_section(valid: &[u8], i: usize, payload: &[u8]) -> Vec<u8> {
    let count = u32::from_le_bytes(valid[12..16].try_into().unwrap()) as usize;
    let (_, off, len) = section_at(valid, i);
    let mut b = valid[..off].to_vec();
    b.extend_from_slice(payload);
    b.extend_from_slice(&valid[off + len..]);
    let delta = payload.len() as i64 - len as i64;
    let e = persist::HEADER_LEN + i * persist::ENTRY_LEN;
    b[e + 16..e + 24].copy_from_slice(&(payload.len() as u64).to_le_bytes());
    for j in i + 1..count {
        let e = persist::HEADER_LEN + j * persist::ENTRY_LEN;
        let o = u64::from_le_bytes(b[e + 8..e + 16].try_into().unwrap()) as i64 + delta;
        b[e + 8..e + 16].copy_from_slice(&(o as u64).to_le_bytes());
    }
    let total = b.len() as u64;
    b[24..32].copy_from_slice(&total.to_le_bytes());
    resign(&mut b);
    b
}

#[test]
fn corrupted_and_random_buffers_are_rejected_without_side_effects() {
    corrupt(TsdfStorage::Fixed);
}

#[test]
fn corrupted_buffers_with_f32_tsdf_are_rejected_without_side_effects() {
    corrupt(TsdfStorage::F32);
}

fn corrupt(storage: TsdfStorage) {
    // Source: seed 1, with frames fused; target: same shapes, seed 2, nothing
    // fused (so a successful restore would show).
    let src_cfg = small_config(1, storage);
    let mut sb = vec![0u8; SceneModel::plan(&src_cfg).unwrap().bytes()];
    let mut src = SceneModel::new(src_cfg, &mut Arena::new(&mut sb)).unwrap();
    fused::fuse_wall(src.tsdf_mut(), 3);
    let mut sfb = vec![0u8; FixedSceneMap::plan(&src_cfg).unwrap().bytes()];
    let mut sfix = FixedSceneMap::new(src_cfg, &mut Arena::new(&mut sfb)).unwrap();
    sfix.export(&src).unwrap();
    let mut valid = Vec::new();
    snapshot(&src, Some(&sfix), &mut valid);

    let dst_cfg = small_config(2, storage);
    let mut db = vec![0u8; SceneModel::plan(&dst_cfg).unwrap().bytes()];
    let mut dst = SceneModel::new(dst_cfg, &mut Arena::new(&mut db)).unwrap();
    let mut dfb = vec![0u8; FixedSceneMap::plan(&dst_cfg).unwrap().bytes()];
    let mut dfix = FixedSceneMap::new(dst_cfg, &mut Arena::new(&mut dfb)).unwrap();
    dfix.export(&dst).unwrap();
    let mut before = Vec::new();
    snapshot(&dst, Some(&dfix), &mut before);
    let (mut before_model, before_fixed) = (Vec::new(), fixed_state(&dfix));
    snapshot(&dst, None, &mut before_model);
    assert_ne!(before, valid);
    assert_ne!(fixed_state(&sfix), before_fixed);
    eprintln!("valid buffer: {} bytes", valid.len());

    // The TSDF section, and the fixed map's (whose TSDF, with fixed storage,
    // is the TSDF section's averages).
    let shared = storage == TsdfStorage::Fixed;
    let tsdf_kind = if shared {
        persist::section::TSDF_FIXED_RLE
    } else {
        persist::section::TSDF_F32_RLE
    };
    let tsdf_idx = 6;
    let fixed_idx = 7;
    assert_eq!(section_at(&valid, tsdf_idx).0, tsdf_kind);
    assert_eq!(
        section_at(&valid, fixed_idx).0,
        persist::section::FIXED_MAP_V2
    );

    let mut now = Vec::new();
    let mut rng = TestRng::new(0xF022);
    let rejected = Cell::new(0usize);
    let accepted = Cell::new(0usize);
    // Restores `buf` into both targets: each that must fail does, and each that
    // fails leaves its target as it was; one that succeeds is put back.
    let mut check = |buf: &[u8],
                     fail_model: bool,
                     fail_fixed: bool,
                     dst: &mut SceneModel<'_>,
                     dfix: &mut FixedSceneMap<'_>| {
        let a = persist::restore(buf, dst);
        let b = persist::restore_fixed(buf, dfix);
        assert!(
            (a.is_err() || !fail_model) && (b.is_err() || !fail_fixed),
            "accepted a corrupted buffer: {a:?} {b:?}"
        );
        snapshot(dst, None, &mut now);
        match &a {
            Err(e) => {
                rejected.set(rejected.get() + 1);
                assert!(now == before_model, "a rejected restore changed the model");
                // Errors are displayable.
                assert!(!e.to_string().is_empty());
            }
            Ok(()) => {
                accepted.set(accepted.get() + 1);
                // Legitimately accepted (an edit that still decodes): put the
                // target back (same fingerprint: the seeds are not part of it).
                persist::restore(&before, dst).unwrap();
            }
        }
        match &b {
            Err(_) => assert!(
                fixed_state(dfix) == before_fixed,
                "a rejected restore changed the fixed map"
            ),
            Ok(()) => persist::restore_fixed(&before, dfix).unwrap(),
        }
    };

    let n = valid.len();
    let mut buf = valid.clone();
    // 1. Single bit flips anywhere (every one changes the bytes: must fail).
    for _ in 0..6000 {
        let i = (rng.next_u64() % (8 * n as u64)) as usize;
        buf[i / 8] ^= 1 << (i % 8);
        check(&buf, true, true, &mut dst, &mut dfix);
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
        check(&buf, true, true, &mut dst, &mut dfix);
        buf[at..at + len].copy_from_slice(&valid[at..at + len]);
    }
    // 3. Truncations: every length in the header and table region, then random.
    for len in (0..512.min(n)).chain((0..2000).map(|_| (rng.next_u64() % n as u64) as usize)) {
        check(&valid[..len], true, true, &mut dst, &mut dfix);
    }
    // 4. Extensions.
    for extra in 1..64 {
        let mut b = valid.clone();
        b.extend((0..extra).map(|_| rng.next_u64() as u8));
        check(&b, true, true, &mut dst, &mut dfix);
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
        resign(&mut b);
        let must_fail =
            !(i >= persist::HEADER_LEN && (i - persist::HEADER_LEN) % persist::ENTRY_LEN < 4);
        check(&b, must_fail, must_fail, &mut dst, &mut dfix);
    }
    // 6. Pure random buffers, with and without a valid-looking header.
    for k in 0..3000 {
        let len = (rng.next_u64() % 4096) as usize;
        let mut b: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
        if k % 2 == 0 && len >= 32 {
            b[..32].copy_from_slice(&valid[..32]);
            b[24..32].copy_from_slice(&(len as u64).to_le_bytes());
        }
        check(&b, true, true, &mut dst, &mut dfix);
    }
    // 7. The run-length coded TSDF, re-signed (so the decoders, not the CRC,
    //    must refuse or tolerate every edit).
    let (_, toff, tlen) = section_at(&valid, tsdf_idx);
    let tsdf = valid[toff..toff + tlen].to_vec();
    let (_, foff, flen) = section_at(&valid, fixed_idx);
    let fsec = valid[foff..foff + flen].to_vec();
    // The fixed map's TSDF part: its 16-byte header, then (with f32 storage) its stream.
    let fixed_tsdf = if shared {
        flen - 16
    } else {
        let mut empty = Vec::new();
        let mut efb = vec![0u8; FixedSceneMap::plan(&src_cfg).unwrap().bytes()];
        let ef = FixedSceneMap::new(src_cfg, &mut Arena::new(&mut efb)).unwrap();
        snapshot(&src, Some(&ef), &mut empty);
        let (_, _, elen) = section_at(&empty, fixed_idx);
        // An all-zero TSDF codes as one run: a varint of 2 (n - 1).
        let mut run = 2 * (sfix.tsdf().len() as u64 - 1);
        let mut run_len = 1;
        while run >= 0x80 {
            run >>= 7;
            run_len += 1;
        }
        elen - 16 - run_len
    };
    eprintln!("TSDF section {tlen} bytes, fixed map's TSDF part at {fixed_tsdf} of {flen}");
    // 7a. Every truncation and some extensions of the TSDF section: the stream
    //     must then end early or late.
    for k in 0..tlen {
        let b = with_section(&valid, tsdf_idx, &tsdf[..k]);
        check(&b, true, shared, &mut dst, &mut dfix);
    }
    for extra in 1..16 {
        let mut p = tsdf.clone();
        p.extend((0..extra).map(|_| rng.next_u64() as u8));
        let b = with_section(&valid, tsdf_idx, &p);
        check(&b, true, shared, &mut dst, &mut dfix);
    }
    // 7b. Every truncation of the fixed map's TSDF part (and random ones before
    //     it), and extensions.
    let cuts = (fixed_tsdf..flen).chain((0..300).map(|_| (rng.next_u64() % flen as u64) as usize));
    for k in cuts {
        let b = with_section(&valid, fixed_idx, &fsec[..k]);
        check(&b, false, true, &mut dst, &mut dfix);
    }
    for extra in 1..16 {
        let mut p = fsec.clone();
        p.extend((0..extra).map(|_| rng.next_u64() as u8));
        let b = with_section(&valid, fixed_idx, &p);
        check(&b, false, true, &mut dst, &mut dfix);
    }
    // 7c. Every byte of both TSDF headers (vertex count, mode, empty value,
    //     reserved): must fail.
    for i in 0..16 {
        for x in [1u8, 0x80, 0xFF] {
            let mut p = tsdf.clone();
            p[i] ^= x;
            let b = with_section(&valid, tsdf_idx, &p);
            check(&b, true, shared, &mut dst, &mut dfix);
            let mut p = fsec.clone();
            p[fixed_tsdf + i] ^= x;
            let b = with_section(&valid, fixed_idx, &p);
            check(&b, false, true, &mut dst, &mut dfix);
        }
    }
    // 7d. Random 1..=4-byte edits of the streams: refused or decoded into some
    //     other volume, never a panic or a partial write.
    let before_rejected = rejected.get();
    let before_accepted = accepted.get();
    for _ in 0..3000 {
        let len = 1 + (rng.next_u64() % 4) as usize;
        let at = 16 + (rng.next_u64() % (tlen - 16 - len + 1) as u64) as usize;
        let mut p = tsdf.clone();
        for k in 0..len {
            p[at + k] ^= (rng.next_u64() % 255) as u8 + 1;
        }
        let b = with_section(&valid, tsdf_idx, &p);
        check(&b, false, false, &mut dst, &mut dfix);
    }
    if !shared {
        for _ in 0..1000 {
            let at = fixed_tsdf + 16 + (rng.next_u64() % (flen - fixed_tsdf - 16) as u64) as usize;
            let mut p = fsec.clone();
            p[at] ^= (rng.next_u64() % 255) as u8 + 1;
            let b = with_section(&valid, fixed_idx, &p);
            check(&b, false, false, &mut dst, &mut dfix);
        }
    }
    eprintln!(
        "stream edits: {} refused, {} decoded",
        rejected.get() - before_rejected,
        accepted.get() - before_accepted
    );
    eprintln!("{} corrupted buffers rejected", rejected.get());
    assert!(rejected.get() > 16_000);

    // The distinct errors.
    let mut b = valid.clone();
    b[0] ^= 1;
    assert_eq!(persist::restore(&b, &mut dst), Err(PersistError::BadMagic));
    for v in [0u8, 3] {
        let mut b = valid.clone();
        b[8] = v;
        assert_eq!(
            persist::restore(&b, &mut dst),
            Err(PersistError::UnsupportedVersion(u32::from(v)))
        );
    }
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
    resign(&mut b);
    assert_eq!(
        persist::restore(&b, &mut dst),
        Err(PersistError::BadSectionTable)
    );
    let b = with_section(&valid, tsdf_idx, &tsdf[..tlen - 1]);
    assert_eq!(
        persist::restore(&b, &mut dst),
        Err(PersistError::BadSection { kind: tsdf_kind })
    );
    let b = with_section(&valid, fixed_idx, &fsec[..flen - 1]);
    assert_eq!(
        persist::restore_fixed(&b, &mut dfix),
        Err(PersistError::BadSection {
            kind: persist::section::FIXED_MAP_V2
        })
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
    assert!(fixed_state(&dfix) == fixed_state(&sfix));
    let (mut a, mut b) = (Vec::new(), Vec::new());
    snapshot(&dst, None, &mut a);
    snapshot(&src, None, &mut b);
    let (_, coff, clen) = section_at(&a, 0);
    assert!(a[coff + clen..a.len() - 4] == b[coff + clen..b.len() - 4]);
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
