//! Float model to fixed-point map (runs once; floats allowed here).
//!
//! Activation scales come from guaranteed bounds, not calibration data, so no
//! hidden activation of any input can saturate by more than rounding:
//! - `f_s` hidden unit `o`: `||w_e||_2 + sum_axes max_k |w_h| + |w_t|` (the
//!   code is unit length, each one-blob axis is non-negative and sums to 1, the
//!   prior is in `[-1, 1]`);
//! - later layers: `sum_k |w_ok| * bound(input k)`.
//!
//! Weight scales are per tensor, `max(max|w| / 32767, max_o sum_k |w_ok| / budget)`
//! with `budget = i32::MAX / x_max - in`, so that [`FixedDense`]'s worst-case
//! accumulator proof holds after rounding.

use super::{
    FixedMapError, FixedSceneMap, BELL_LUT_LEN, INPUT_ONE, LOGIT_FRAC_BITS, SIGMOID_LUT_LEN,
    TANH_LUT_LEN,
};
use crate::encoding::hashgrid::MAX_LEVELS;
use crate::nn::fixed::{quantize, quantize_with_scale, FixedDense, FixedError, Requantize};
use crate::scene::SceneModel;
use crate::tsdf::TsdfData;

/// Per-tensor scale honouring both the i16 range and the accumulator budget.
fn weight_scale(w: &[f32], in_dim: usize, x_max: i32) -> Result<f32, FixedError> {
    let mut maxabs = 0.0f32;
    let mut rowmax = 0.0f32;
    for row in w.chunks_exact(in_dim.max(1)) {
        let mut s = 0.0f32;
        for &v in row {
            if !v.is_finite() {
                return Err(FixedError::NonFinite);
            }
            maxabs = maxabs.max(v.abs());
            s += v.abs();
        }
        rowmax = rowmax.max(s);
    }
    let budget = (i32::MAX / x_max.max(1)) as f32 - in_dim as f32 - 1.0;
    if budget <= 0.0 {
        return Err(FixedError::AccumulatorOverflow);
    }
    let s = (maxabs / 32_767.0).max(rowmax / budget);
    Ok(if s > 0.0 { s } else { 1.0 })
}

/// Largest `sum_k |w_ok| * bound_k` over the rows (`bound_k` given per input).
fn row_bound(w: &[f32], in_dim: usize, bound: impl Fn(usize) -> f32) -> f32 {
    w.chunks_exact(in_dim.max(1))
        .map(|row| {
            row.iter()
                .enumerate()
                .map(|(k, v)| v.abs() * bound(k))
                .sum::<f32>()
        })
        .fold(0.0, f32::max)
}

/// `sum_d max_k |row[start + d bins + k]|` (one-blob axes: non-negative, sum 1).
fn oneblob_bound(row: &[f32], start: usize, bins: usize) -> f32 {
    (0..3)
        .map(|d| {
            row.iter()
                .skip(start + d * bins)
                .take(bins)
                .fold(0.0f32, |m, v| m.max(v.abs()))
        })
        .sum()
}

pub(super) fn export(
    map: &mut FixedSceneMap<'_>,
    model: &SceneModel<'_>,
) -> Result<(), FixedMapError> {
    if model.config() != &map.config {
        return Err(FixedMapError::ConfigMismatch);
    }
    let d = map.dims;
    let mut params = super::FixedParams::ZERO;

    // Hash table: one scale per level, then multipliers to the largest.
    let grid = model.encoder().grid();
    let table = grid.table();
    let mut s_ref = 0.0f32;
    for (l, lv) in grid.levels().iter().enumerate().take(MAX_LEVELS) {
        let r = 2 * lv.offset as usize..2 * (lv.offset as usize + lv.size as usize);
        let (Some(src), Some(dst)) = (table.get(r.clone()), map.table.get_mut(r)) else {
            return Err(FixedMapError::ConfigMismatch);
        };
        params.level_scale[l] = quantize::<i16>(src, dst)?;
        s_ref = s_ref.max(params.level_scale[l]);
    }
    for l in 0..d.levels.min(MAX_LEVELS) {
        let m = libm::round(f64::from(params.level_scale[l] / s_ref) * 16_777_216.0);
        params.level_mul[l] = m.clamp(0.0, 16_777_216.0) as i32;
    }

    // Codes: unit length, Q15.
    let codes = model.encoder().codebook().codes();
    if codes.len() != map.codes.len() {
        return Err(FixedMapError::ConfigMismatch);
    }
    for (q, &c) in map.codes.iter_mut().zip(codes) {
        if !c.is_finite() {
            return Err(FixedError::NonFinite.into());
        }
        *q = crate::math::round(c * 32_768.0).clamp(-32_767.0, 32_767.0) as i16;
    }
    map.refresh_code_norms();

    // TSDF averages, as the fixed storage's lookups read them.
    if !map.tsdf.is_empty() {
        match model.tsdf().data() {
            TsdfData::Fixed { value, .. } if value.len() == map.tsdf.len() => {
                map.tsdf.copy_from_slice(value);
            }
            _ => {
                let r = d.tsdf_resolution as u32;
                let mut idx = 0;
                for k in 0..r {
                    for j in 0..r {
                        for i in 0..r {
                            if let Some(v) = map.tsdf.get_mut(idx) {
                                *v = model.tsdf().vertex_fixed(i, j, k).unwrap_or(0);
                            }
                            idx += 1;
                        }
                    }
                }
            }
        }
    }

    // Networks.
    let shapes = d.layer_shapes();
    let counts = d.weight_counts();
    let x_max = d.layer_x_max();
    let sdf_p = model.sdf_params();
    let rgb_p = model.rgb_params();
    if sdf_p.len() != counts[0] + counts[1] || rgb_p.len() != counts[2] + counts[3] + counts[4] {
        return Err(FixedMapError::ConfigMismatch);
    }
    let float_layers: [&[f32]; 5] = [
        &sdf_p[..counts[0]],
        &sdf_p[counts[0]..],
        &rgb_p[..counts[2]],
        &rgb_p[counts[2]..counts[2] + counts[3]],
        &rgb_p[counts[2] + counts[3]..],
    ];
    let mut off = 0;
    for l in 0..5 {
        let s = weight_scale(float_layers[l], shapes[l].1, x_max[l])?;
        params.weight_scale[l] = s;
        let dst = &mut map.weights[off..off + counts[l]];
        quantize_with_scale(float_layers[l], s, 32_767, dst)?;
        // The proof the query relies on, checked once here.
        FixedDense::with_bound(dst, shapes[l].0, shapes[l].1, x_max[l])?;
        off += counts[l];
    }
    let [w1, w2, c1, c2, _] = float_layers;
    let [s1, s2, sc1, sc2, sc3] = params.weight_scale;
    let fd = d.feature;
    let tsdf_row = fd + 3 * d.bins;

    // f_s hidden bound (structured inputs), then the chain of scales.
    let b1 = w1
        .chunks_exact(d.input)
        .map(|row| {
            let e: f32 = row[..fd].iter().map(|v| v * v).sum();
            crate::math::sqrt(e) + oneblob_bound(row, fd, d.bins) + row[tsdf_row].abs()
        })
        .fold(0.0f32, f32::max)
        .max(1e-6);
    let h1 = b1 / 32_767.0;
    let geo_bound = w2
        .chunks_exact(d.sdf_hidden)
        .skip(1)
        .map(|row| row.iter().map(|v| v.abs()).sum::<f32>() * b1)
        .fold(0.0f32, f32::max);
    let cin = geo_bound.max(1.0) / 32_767.0;
    let bc1 = c1
        .chunks_exact(d.rgb_in())
        .map(|row| {
            row[..d.geo].iter().map(|v| v.abs()).sum::<f32>() * geo_bound
                + oneblob_bound(row, d.geo, d.bins)
        })
        .fold(0.0f32, f32::max)
        .max(1e-6);
    let hc1 = bc1 / 32_767.0;
    let bc2 = row_bound(c2, d.rgb_hidden, |_| bc1).max(1e-6);
    let hc2 = bc2 / 32_767.0;
    params.act_scale = [h1, cin, hc1, hc2];
    let one = 1.0 / INPUT_ONE as f32;
    params.rq_sdf_hidden = Requantize::from_ratio(s1 * one / h1)?;
    params.rq_sdf = Requantize::from_ratio(s2 * h1 * 65_536.0)?;
    params.rq_geo = Requantize::from_ratio(s2 * h1 / cin)?;
    params.rq_oneblob = Requantize::from_ratio(one / cin)?;
    params.rq_rgb_hidden1 = Requantize::from_ratio(sc1 * cin / hc1)?;
    params.rq_rgb_hidden2 = Requantize::from_ratio(sc2 * hc1 / hc2)?;
    params.rq_logit = Requantize::from_ratio(sc3 * hc2 * (1u32 << LOGIT_FRAC_BITS) as f32)?;

    // Tables.
    for (i, v) in map.lut_sigmoid.iter_mut().enumerate().take(SIGMOID_LUT_LEN) {
        let x = -16.0 + i as f32 / 32.0;
        *v = crate::math::round(crate::math::sigmoid(x) * 32_767.0) as i16;
    }
    for (i, v) in map.lut_tanh.iter_mut().enumerate().take(TANH_LUT_LEN) {
        let t = -1.0 + i as f32 / 512.0;
        *v = crate::math::round(crate::math::tanh(t) * INPUT_ONE as f32) as i16;
    }
    for (i, v) in map.lut_bell.iter_mut().enumerate().take(BELL_LUT_LEN) {
        let a = i as f64 / 64.0;
        let sp = 1.0 / (1.0 + crate::math::exp_f64(-a));
        *v = libm::round(sp * (1.0 - sp) * 1_073_741_824.0) as u32;
    }
    if !params.is_valid() {
        return Err(FixedMapError::Unsupported);
    }
    map.params = params;
    Ok(())
}
