//! The fixed-point map section:
//! ```text
//! level_mul     i32 x 24     level_scale  f32 x 24
//! weight_scale  f32 x 5      act_scale    f32 x 4
//! requantizers  7 x { multiplier i32, shift u32 }
//! hash table    i16 x 2 entries      codes      i16 x codes dim
//! TSDF          i16 x vertices       weights    i16 (five layers)
//! sigmoid LUT   i16 x 1025           tanh LUT   i16 x 1025
//! bell LUT      u32 x 1537
//! ```
//! Every length follows from the configuration (pinned by the fingerprint).

use super::codec::{get_i16s, get_u32s, put_f32s, put_i16s, put_i32s, put_u32s, Reader};
use crate::encoding::hashgrid::MAX_LEVELS;
use crate::fixed_map::{FixedParams, FixedSceneMap};
use crate::nn::fixed::{FixedDense, Requantize};

const PARAMS_LEN: usize = 4 * MAX_LEVELS + 4 * MAX_LEVELS + 4 * 5 + 4 * 4 + 7 * 8;

/// Bytes of the section for `map`.
pub(super) fn len(map: &FixedSceneMap<'_>) -> usize {
    PARAMS_LEN
        + 2 * (map.table.len() + map.codes.len() + map.tsdf.len() + map.weights.len())
        + 2 * (map.lut_sigmoid.len() + map.lut_tanh.len())
        + 4 * map.lut_bell.len()
}

/// Writes the section (`dst` is exactly [`len`] bytes).
pub(super) fn write(map: &FixedSceneMap<'_>, dst: &mut [u8]) {
    let p = &map.params;
    let mut off = 0;
    let mut next = |n: usize| {
        let s = off..off + n;
        off += n;
        s
    };
    let r = next(4 * MAX_LEVELS);
    put_i32s(&mut dst[r], &p.level_mul);
    let r = next(4 * MAX_LEVELS);
    put_f32s(&mut dst[r], &p.level_scale);
    let r = next(20);
    put_f32s(&mut dst[r], &p.weight_scale);
    let r = next(16);
    put_f32s(&mut dst[r], &p.act_scale);
    for rq in p.requantizers() {
        let r = next(8);
        dst[r.start..r.start + 4].copy_from_slice(&rq.multiplier.to_le_bytes());
        dst[r.start + 4..r.end].copy_from_slice(&rq.shift.to_le_bytes());
    }
    for arr in [
        &*map.table,
        &*map.codes,
        &*map.tsdf,
        &*map.weights,
        &*map.lut_sigmoid,
        &*map.lut_tanh,
    ] {
        let r = next(2 * arr.len());
        put_i16s(&mut dst[r], arr);
    }
    let r = next(4 * map.lut_bell.len());
    put_u32s(&mut dst[r], map.lut_bell);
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
/// accumulator proof (read straight from the bytes; nothing is written).
pub(super) fn validate(map: &FixedSceneMap<'_>, src: &[u8]) -> Option<()> {
    if src.len() != len(map) || !read_params(src)?.is_valid() {
        return None;
    }
    let start = PARAMS_LEN + 2 * (map.table.len() + map.codes.len() + map.tsdf.len());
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

/// Reads a validated section into `map`.
pub(super) fn read(map: &mut FixedSceneMap<'_>, src: &[u8]) {
    if let Some(p) = read_params(src) {
        map.params = p;
    }
    let mut off = PARAMS_LEN;
    let mut next = |n: usize| {
        let s = src.get(off..off + n).unwrap_or(&[]);
        off += n;
        s
    };
    for arr in [
        &mut *map.table,
        &mut *map.codes,
        &mut *map.tsdf,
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
}
