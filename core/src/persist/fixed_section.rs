//! The fixed-point map section. Version 2 (`FIXED_MAP_V2`):
//! ```text
//! level_mul     i32 x 24     level_scale  f32 x 24
//! weight_scale  f32 x 5      act_scale    f32 x 4
//! requantizers  7 x { multiplier i32, shift u32 }
//! hash table    i16 x 2 entries      codes      i16 x codes dim
//! weights       i16 (five layers)
//! sigmoid LUT   i16 x 1025           tanh LUT   i16 x 1025
//! bell LUT      u32 x 1537
//! TSDF          mode u8 | 0 x 7 | vertices u64 | [value stream]
//! ```
//! TSDF mode 0: the values follow as a run-length coded stream ([`super::rle`]);
//! mode 1: they are the averages of the file's `TSDF_FIXED_RLE` section (the
//! map was exported from a model with fixed TSDF storage, whose averages it
//! copies), and nothing follows.
//!
//! Version 1 (`FIXED_MAP`, read only) has the same fields up to the codes, then
//! the TSDF as `i16 x vertices`, then the weights and the LUTs.
//!
//! Every fixed length follows from the configuration (pinned by the fingerprint).

use super::codec::{get_i16s, get_u32s, put_f32s, put_i16s, put_i32s, put_u32s, Reader};
use super::rle::{self, Count, FixedTargets, Out, Write};
use crate::encoding::hashgrid::MAX_LEVELS;
use crate::fixed_map::{FixedParams, FixedSceneMap};
use crate::nn::fixed::{FixedDense, Requantize};

const PARAMS_LEN: usize = 4 * MAX_LEVELS + 4 * MAX_LEVELS + 4 * 5 + 4 * 4 + 7 * 8;

/// Header bytes of the version 2 TSDF part.
const TSDF_HEAD: usize = 16;

/// Bytes of everything but the TSDF.
fn fixed_len(map: &FixedSceneMap<'_>) -> usize {
    PARAMS_LEN
        + 2 * (map.table.len() + map.codes.len() + map.weights.len())
        + 2 * (map.lut_sigmoid.len() + map.lut_tanh.len())
        + 4 * map.lut_bell.len()
}

/// Bytes of a version 1 section for `map`.
pub(super) fn len_v1(map: &FixedSceneMap<'_>) -> usize {
    fixed_len(map) + 2 * map.tsdf.len()
}

/// Writes the TSDF part (mode, vertex count, stream unless shared).
fn encode_tsdf(map: &FixedSceneMap<'_>, shared: bool, o: &mut impl Out) {
    o.bytes(&[u8::from(shared), 0, 0, 0, 0, 0, 0, 0]);
    o.bytes(&(map.tsdf.len() as u64).to_le_bytes());
    if !shared {
        rle::encode_values(map.tsdf, o);
    }
}

/// Bytes of the section for `map`; `shared`: its TSDF is the averages of the
/// file's `TSDF_FIXED_RLE` section.
pub(super) fn len(map: &FixedSceneMap<'_>, shared: bool) -> usize {
    let mut c = Count(0);
    encode_tsdf(map, shared, &mut c);
    fixed_len(map) + c.0
}

/// Writes the section (`dst` is exactly [`len`] bytes).
pub(super) fn write(map: &FixedSceneMap<'_>, shared: bool, dst: &mut [u8]) {
    let p = &map.params;
    // `dst` is `len(map, shared)` bytes: every piece fits. A short `dst` would
    // leave the rest unwritten rather than panic.
    let mut rest = dst;
    let mut next = |n: usize| {
        let (head, tail) = core::mem::take(&mut rest)
            .split_at_mut_checked(n)
            .unwrap_or_default();
        rest = tail;
        head
    };
    put_i32s(next(4 * MAX_LEVELS), &p.level_mul);
    put_f32s(next(4 * MAX_LEVELS), &p.level_scale);
    put_f32s(next(20), &p.weight_scale);
    put_f32s(next(16), &p.act_scale);
    for rq in p.requantizers() {
        if let Ok::<&mut [u8; 8], _>(d) = next(8).try_into() {
            d[..4].copy_from_slice(&rq.multiplier.to_le_bytes());
            d[4..].copy_from_slice(&rq.shift.to_le_bytes());
        }
    }
    for arr in [
        &*map.table,
        &*map.codes,
        &*map.weights,
        &*map.lut_sigmoid,
        &*map.lut_tanh,
    ] {
        put_i16s(next(2 * arr.len()), arr);
    }
    put_u32s(next(4 * map.lut_bell.len()), map.lut_bell);
    encode_tsdf(map, shared, &mut Write::new(rest));
}

/// The scalar parameters of a section (`None` if too short).
fn read_params(src: &[u8]) -> Option<FixedParams> {
    let mut p = FixedParams::ZERO;
    let mut r = Reader::new(src);
    for v in p.level_mul.iter_mut() {
        *v = r.i32()?;
    }
    for v in p.level_scale.iter_mut() {
        *v = r.f32()?;
    }
    for v in p.weight_scale.iter_mut() {
        *v = r.f32()?;
    }
    for v in p.act_scale.iter_mut() {
        *v = r.f32()?;
    }
    let mut rq = [Requantize {
        multiplier: 0,
        shift: 0,
    }; 7];
    for q in rq.iter_mut() {
        q.multiplier = r.i32()?;
        q.shift = r.u32()?;
    }
    p.set_requantizers(rq);
    Some(p)
}

/// Checks what the integer query relies on: parameter ranges and every layer's
/// accumulator proof, for weights starting at byte `start` (read straight from
/// the bytes; nothing is written).
fn validate_params(map: &FixedSceneMap<'_>, src: &[u8], start: usize) -> Option<()> {
    if !read_params(src)?.is_valid() {
        return None;
    }
    let d = map.dims();
    let mut off = start;
    let mut row = [0i16; 4096];
    for (l, ((out, inp), x_max)) in d
        .layer_shapes()
        .into_iter()
        .zip(d.layer_x_max())
        .enumerate()
    {
        let n = d.weight_counts()[l];
        let bytes = src.get(off..off + 2 * n)?;
        // One row at a time through the same proof the query runs.
        for r in 0..out {
            let w = row.get_mut(..inp)?;
            get_i16s(bytes.get(2 * r * inp..2 * (r + 1) * inp)?, w);
            FixedDense::with_bound(w, 1, inp, x_max).ok()?;
        }
        off += 2 * n;
    }
    Some(())
}

/// Checks a version 1 section.
pub(super) fn validate_v1(map: &FixedSceneMap<'_>, src: &[u8]) -> Option<()> {
    if src.len() != len_v1(map) {
        return None;
    }
    let start = PARAMS_LEN + 2 * (map.table.len() + map.codes.len() + map.tsdf.len());
    validate_params(map, src, start)
}

/// Whether a version 2 section's TSDF is shared (`None`: the section is too
/// short or its TSDF header is malformed).
pub(super) fn shares_tsdf(map: &FixedSceneMap<'_>, src: &[u8]) -> Option<bool> {
    let mut r = Reader::new(src.get(fixed_len(map)..)?);
    let head = r.bytes(8)?;
    let vertices = usize::try_from(r.u64()?).ok()?;
    let mode = head.first().copied()?;
    if mode > 1 || head.iter().skip(1).any(|&b| b != 0) || vertices != map.tsdf.len() {
        return None;
    }
    Some(mode == 1)
}

/// Checks a version 2 section; `shared`: the file's `TSDF_FIXED_RLE` section
/// when [`shares_tsdf`] says the TSDF is there.
pub(super) fn validate(map: &FixedSceneMap<'_>, src: &[u8], shared: Option<&[u8]>) -> Option<()> {
    let is_shared = shares_tsdf(map, src)?;
    let start = PARAMS_LEN + 2 * (map.table.len() + map.codes.len());
    validate_params(map, src, start)?;
    let own = src.get(fixed_len(map) + TSDF_HEAD..)?;
    read_tsdf(
        map.tsdf.len(),
        tsdf_empty(map),
        own,
        is_shared,
        shared,
        None,
    )
}

/// The TSDF's empty value in fixed point.
fn tsdf_empty(map: &FixedSceneMap<'_>) -> i16 {
    map.config.query.tsdf_volume.empty_fixed()
}

/// Decodes the `n` TSDF values of a version 2 section (`own`: the bytes after
/// its TSDF header), into `dst` if given.
fn read_tsdf(
    n: usize,
    empty: i16,
    own: &[u8],
    is_shared: bool,
    shared: Option<&[u8]>,
    dst: Option<&mut [i16]>,
) -> Option<()> {
    if is_shared {
        let t = FixedTargets {
            sums: None,
            values: dst,
        };
        own.is_empty().then_some(())?;
        rle::read_fixed(shared?, n, empty, t)
    } else {
        let mut r = Reader::new(own);
        rle::decode_values(&mut r, n, dst)?;
        r.at_end().then_some(())
    }
}

/// Reads the arrays of a validated section (version 1 or 2 order) into `map`;
/// returns the offset after them.
fn read_arrays(map: &mut FixedSceneMap<'_>, src: &[u8], v1: bool) -> usize {
    if let Some(p) = read_params(src) {
        map.params = p;
    }
    let mut off = PARAMS_LEN;
    let mut next = |n: usize| {
        let s = src.get(off..off + n).unwrap_or(&[]);
        off += n;
        s
    };
    let tsdf: &mut [i16] = if v1 { &mut *map.tsdf } else { &mut [] };
    for arr in [
        &mut *map.table,
        &mut *map.codes,
        tsdf,
        &mut *map.weights,
        &mut *map.lut_sigmoid,
        &mut *map.lut_tanh,
    ] {
        let n = 2 * arr.len();
        get_i16s(next(n), arr);
    }
    let n = 4 * map.lut_bell.len();
    get_u32s(next(n), map.lut_bell);
    map.refresh_code_norms();
    off
}

/// Reads a validated version 1 section into `map`.
pub(super) fn read_v1(map: &mut FixedSceneMap<'_>, src: &[u8]) {
    read_arrays(map, src, true);
}

/// Reads a section [`validate`] accepted (with the same `shared`) into `map`.
pub(super) fn read(map: &mut FixedSceneMap<'_>, src: &[u8], shared: Option<&[u8]>) {
    let Some(is_shared) = shares_tsdf(map, src) else {
        return;
    };
    let off = read_arrays(map, src, false);
    let own = src.get(off + TSDF_HEAD..).unwrap_or(&[]);
    let (n, empty) = (map.tsdf.len(), tsdf_empty(map));
    let _ = read_tsdf(n, empty, own, is_shared, shared, Some(&mut *map.tsdf));
}
