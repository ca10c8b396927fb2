//! Run-length coding of the TSDF volume (format version 2).
//!
//! A volume is coded as a stream of per-vertex *states* in storage order
//! (`i + res * (j + res * k)`), each `F` u32 fields. The stream is a sequence of
//! tokens, each an unsigned LEB128 varint `t` (at most 10 bytes):
//! - `t` even: `t / 2 + 1` vertices repeating the previous state;
//! - `t` odd: `t / 2 + 1` literal vertices follow, each field as the LEB128
//!   varint of the zigzag of its wrapping i32 difference from the previous
//!   vertex's (at most 5 bytes, value below `2^32`).
//!
//! The state before the first vertex is all zero. The stream ends after exactly
//! the section's vertex count; runs or literals past it are errors.
//!
//! States, chosen so that an unobserved vertex is all zero and a vertex only ever
//! seen in free space (every contribution truncated to `+1`) repeats its
//! neighbours, whatever its count:
//! - fixed storage: `(count, count * 32767 - sum)` (wrapping i32 arithmetic, so
//!   that every stored state round-trips), then, unless the averages are
//!   derived, a second stream of one field, the average as u16 bits;
//! - f32 storage: `(count bits, sum bits ^ count bits)`;
//! - the fixed-point map's TSDF: one field, the i16 value as u16 bits.
//!
//! Sections:
//! ```text
//! TSDF_FIXED_RLE  vertices u64 | averages u8 (0 derived, 1 stored) | 0 u8
//!                 | empty value i16 (fixed point) | 0 u32 | stream | [stream]
//! TSDF_F32_RLE    vertices u64 | 0 u64 | stream
//! ```
//! "Derived" averages are `round(sum / count)` as fusion computes them (the
//! empty value where `count == 0`): the encoder checks that every stored average
//! is, and stores them otherwise.

use super::codec::Reader;
use crate::tsdf::{average_q, TsdfData, TsdfDataMut, TsdfVolume, FIXED_ONE};

/// `+1` in fixed storage.
const ONE: i32 = FIXED_ONE as i32;

/// Where encoded bytes go: only counted, or written.
pub(super) trait Out {
    fn byte(&mut self, b: u8);

    fn bytes(&mut self, bs: &[u8]) {
        for &b in bs {
            self.byte(b);
        }
    }
}

/// Counts bytes.
pub(super) struct Count(pub(super) usize);

impl Out for Count {
    #[inline]
    fn byte(&mut self, _: u8) {
        self.0 += 1;
    }
}

/// Writes into a slice (bytes past its end are dropped: callers size it with
/// [`Count`] first).
pub(super) struct Write<'b> {
    buf: &'b mut [u8],
    pos: usize,
}

impl<'b> Write<'b> {
    pub(super) fn new(buf: &'b mut [u8]) -> Self {
        Self { buf, pos: 0 }
    }
}

impl Out for Write<'_> {
    #[inline]
    fn byte(&mut self, b: u8) {
        if let Some(d) = self.buf.get_mut(self.pos) {
            *d = b;
        }
        self.pos += 1;
    }
}

#[inline]
fn put_varint(o: &mut impl Out, mut v: u64) {
    while v >= 0x80 {
        o.byte(v as u8 | 0x80);
        v >>= 7;
    }
    o.byte(v as u8);
}

/// An unsigned LEB128 varint of at most 10 bytes that fits a u64.
#[inline]
fn varint(r: &mut Reader<'_>) -> Option<u64> {
    let mut v = 0u64;
    for k in 0..10 {
        let b = r.u8()?;
        // The tenth byte holds bit 63 only.
        if k == 9 && b > 1 {
            return None;
        }
        v |= u64::from(b & 0x7F) << (7 * k);
        if b & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

#[inline]
fn zigzag(d: i32) -> u32 {
    ((d << 1) ^ (d >> 31)) as u32
}

#[inline]
fn unzigzag(v: u32) -> i32 {
    (v >> 1) as i32 ^ -((v & 1) as i32)
}

/// Codes the `n` states `state(0..n)`.
fn encode<const F: usize>(n: usize, state: impl Fn(usize) -> [u32; F], o: &mut impl Out) {
    let mut prev = [0u32; F];
    let mut i = 0;
    while i < n {
        let mut j = i;
        if state(i) == prev {
            while j < n && state(j) == prev {
                j += 1;
            }
            put_varint(o, ((j - i - 1) as u64) << 1);
        } else {
            // Literals up to the first vertex that repeats its predecessor.
            let mut p = prev;
            while j < n {
                let s = state(j);
                if s == p {
                    break;
                }
                p = s;
                j += 1;
            }
            put_varint(o, (((j - i - 1) as u64) << 1) | 1);
            for k in i..j {
                let s = state(k);
                for f in 0..F {
                    put_varint(o, u64::from(zigzag(s[f].wrapping_sub(prev[f]) as i32)));
                }
                prev = s;
            }
        }
        i = j;
    }
}

/// Decodes `n` states from `r`, handing each run to `put(first, len, state)`;
/// `None` on a malformed stream or when `put` refuses a state.
fn decode<const F: usize>(
    r: &mut Reader<'_>,
    n: usize,
    mut put: impl FnMut(usize, usize, [u32; F]) -> Option<()>,
) -> Option<()> {
    let mut prev = [0u32; F];
    let mut i = 0;
    while i < n {
        let t = varint(r)?;
        let len = usize::try_from(t >> 1).ok()?.checked_add(1)?;
        if len > n - i {
            return None;
        }
        if t & 1 == 0 {
            put(i, len, prev)?;
        } else {
            for k in i..i + len {
                for f in prev.iter_mut() {
                    let d = u32::try_from(varint(r)?).ok()?;
                    *f = f.wrapping_add(unzigzag(d) as u32);
                }
                put(k, 1, prev)?;
            }
        }
        i += len;
    }
    Some(())
}

#[inline]
fn fixed_state(sum: i32, count: u16) -> [u32; 2] {
    let full = i32::from(count).wrapping_mul(ONE);
    [u32::from(count), full.wrapping_sub(sum) as u32]
}

#[inline]
fn fixed_from_state(s: [u32; 2]) -> Option<(i32, u16)> {
    let count = u16::try_from(s[0]).ok()?;
    let full = i32::from(count).wrapping_mul(ONE);
    Some((full.wrapping_sub(s[1] as i32), count))
}

/// The average fusion stores for `sum` and `count`.
#[inline]
fn derived(sum: i32, count: u16, empty: i16) -> i16 {
    if count == 0 {
        empty
    } else {
        average_q(sum, count)
    }
}

#[inline]
fn value_state(v: i16) -> [u32; 1] {
    [u32::from(v as u16)]
}

#[inline]
fn value_from_state(s: [u32; 1]) -> Option<i16> {
    Some(u16::try_from(s[0]).ok()? as i16)
}

/// Whether every average of a fixed-storage volume is the one fusion derives.
fn averages_derived(sum: &[i32], count: &[u16], value: &[i16], empty: i16) -> bool {
    sum.len() == value.len()
        && count.len() == value.len()
        && sum
            .iter()
            .zip(count)
            .zip(value)
            .all(|((&s, &c), &v)| derived(s, c, empty) == v)
}

/// Codes the volume's section.
fn encode_volume(vol: &TsdfVolume<'_>, o: &mut impl Out) {
    match vol.data() {
        TsdfData::Fixed { sum, count, value } => {
            let empty = vol.config().empty_fixed();
            let stored = !averages_derived(sum, count, value, empty);
            let n = value.len();
            o.bytes(&(n as u64).to_le_bytes());
            o.bytes(&[u8::from(stored), 0]);
            o.bytes(&empty.to_le_bytes());
            o.bytes(&[0; 4]);
            let at = |i: usize| {
                fixed_state(
                    sum.get(i).copied().unwrap_or(0),
                    count.get(i).copied().unwrap_or(0),
                )
            };
            encode(n, at, o);
            if stored {
                encode_values(value, o);
            }
        }
        TsdfData::F32 { sum, count } => {
            let n = count.len();
            o.bytes(&(n as u64).to_le_bytes());
            o.bytes(&[0; 8]);
            let at = |i: usize| {
                let c = count.get(i).map_or(0, |x| x.to_bits());
                let s = sum.get(i).map_or(0, |x| x.to_bits());
                [c, s ^ c]
            };
            encode(n, at, o);
        }
    }
}

/// Codes a stream of i16 values.
pub(super) fn encode_values(value: &[i16], o: &mut impl Out) {
    let at = |i: usize| value_state(value.get(i).copied().unwrap_or(0));
    encode(value.len(), at, o);
}

/// Bytes of the volume's section.
pub(super) fn volume_len(vol: &TsdfVolume<'_>) -> usize {
    let mut c = Count(0);
    encode_volume(vol, &mut c);
    c.0
}

/// Writes the volume's section (`dst` is [`volume_len`] bytes).
pub(super) fn write_volume(vol: &TsdfVolume<'_>, dst: &mut [u8]) {
    encode_volume(vol, &mut Write::new(dst));
}

/// Decodes a stream of `n` i16 values, into `dst` if given.
pub(super) fn decode_values(
    r: &mut Reader<'_>,
    n: usize,
    mut dst: Option<&mut [i16]>,
) -> Option<()> {
    decode::<1>(r, n, |at, len, s| {
        let v = value_from_state(s)?;
        if let Some(d) = dst.as_deref_mut() {
            d.get_mut(at..at + len)?.fill(v);
        }
        Some(())
    })
}

/// Targets of a fixed-storage section: sums and counts, and averages.
#[derive(Default)]
pub(super) struct FixedTargets<'t> {
    pub(super) sums: Option<(&'t mut [i32], &'t mut [u16])>,
    pub(super) values: Option<&'t mut [i16]>,
}

/// Checks a `TSDF_FIXED_RLE` section of `n` vertices with empty value `empty`,
/// writing into `t`'s targets as it decodes. Check with empty targets first: a
/// malformed section can fail after some of them were written.
pub(super) fn read_fixed(src: &[u8], n: usize, empty: i16, mut t: FixedTargets<'_>) -> Option<()> {
    let mut r = Reader::new(src);
    let (vertices, mode, pad, e, pad2) = (r.u64()?, r.u8()?, r.u8()?, r.i16()?, r.u32()?);
    let n_ok = usize::try_from(vertices).ok()? == n;
    if !n_ok || mode > 1 || pad != 0 || pad2 != 0 || e != empty {
        return None;
    }
    let stored = mode == 1;
    decode::<2>(&mut r, n, |at, len, s| {
        let (sum, count) = fixed_from_state(s)?;
        let range = at..at + len;
        if let Some((ds, dc)) = t.sums.as_mut() {
            ds.get_mut(range.clone())?.fill(sum);
            dc.get_mut(range.clone())?.fill(count);
        }
        if !stored {
            if let Some(v) = t.values.as_deref_mut() {
                v.get_mut(range)?.fill(derived(sum, count, e));
            }
        }
        Some(())
    })?;
    if stored {
        decode_values(&mut r, n, t.values)?;
    }
    r.at_end().then_some(())
}

/// Checks a `TSDF_F32_RLE` section of `n` vertices, writing into `dst` (sums,
/// counts) as it decodes; check with `None` first.
fn read_f32(src: &[u8], n: usize, mut dst: Option<(&mut [f32], &mut [f32])>) -> Option<()> {
    let mut r = Reader::new(src);
    let (vertices, pad) = (r.u64()?, r.u64()?);
    if usize::try_from(vertices).ok()? != n || pad != 0 {
        return None;
    }
    decode::<2>(&mut r, n, |at, len, s| {
        if let Some((ds, dc)) = dst.as_mut() {
            ds.get_mut(at..at + len)?.fill(f32::from_bits(s[1] ^ s[0]));
            dc.get_mut(at..at + len)?.fill(f32::from_bits(s[0]));
        }
        Some(())
    })?;
    r.at_end().then_some(())
}

/// Checks the volume's section (of the kind its storage needs) without writing.
pub(super) fn check_volume(src: &[u8], vol: &TsdfVolume<'_>) -> Option<()> {
    let empty = vol.config().empty_fixed();
    match vol.data() {
        TsdfData::Fixed { value, .. } => {
            read_fixed(src, value.len(), empty, FixedTargets::default())
        }
        TsdfData::F32 { count, .. } => read_f32(src, count.len(), None),
    }
}

/// Decodes a section [`check_volume`] accepted into `vol`.
pub(super) fn read_volume(src: &[u8], vol: &mut TsdfVolume<'_>) -> Option<()> {
    let empty = vol.config().empty_fixed();
    match vol.data_mut() {
        TsdfDataMut::Fixed { sum, count, value } => {
            let n = value.len();
            let t = FixedTargets {
                sums: Some((sum, count)),
                values: Some(value),
            };
            read_fixed(src, n, empty, t)
        }
        TsdfDataMut::F32 { sum, count } => {
            let n = count.len();
            read_f32(src, n, Some((sum, count)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip<const F: usize>(states: &[[u32; F]]) -> usize {
        let mut c = Count(0);
        encode(states.len(), |i| states[i], &mut c);
        let mut buf = [0u8; 4096];
        let buf = &mut buf[..c.0];
        encode(states.len(), |i| states[i], &mut Write::new(buf));
        let mut got = [[0u32; F]; 64];
        let mut r = Reader::new(buf);
        decode::<F>(&mut r, states.len(), |at, len, s| {
            got[at..at + len].fill(s);
            Some(())
        })
        .unwrap();
        assert!(r.at_end());
        assert_eq!(&got[..states.len()], states);
        c.0
    }

    #[test]
    fn streams_round_trip_and_runs_are_short() {
        // All zero: one token.
        assert_eq!(roundtrip(&[[0u32, 0]; 60]), 1);
        // Extremes of the wrapping differences.
        let s = [
            [u32::MAX, 0],
            [0, u32::MAX],
            [0x8000_0000, 0x7FFF_FFFF],
            [0x8000_0000, 0x7FFF_FFFF],
            [1, 2],
        ];
        roundtrip(&s);
        let mut v = [[0u32; 1]; 50];
        for (i, x) in v.iter_mut().enumerate() {
            x[0] = (i as u32 / 7) * 40_000;
        }
        roundtrip(&v);
        for d in [0, 1, -1, i32::MAX, i32::MIN] {
            assert_eq!(unzigzag(zigzag(d)), d);
        }
    }

    #[test]
    fn malformed_streams_are_refused() {
        let ok = |bytes: &[u8], n: usize| {
            let mut r = Reader::new(bytes);
            decode::<1>(&mut r, n, |_, _, _| Some(())).is_some()
        };
        assert!(ok(&[0x06], 4)); // a run of 4
        assert!(!ok(&[0x08], 4)); // a run of 5: past the end
        assert!(!ok(&[0x03, 0x02], 2)); // 2 literals, 1 given
        assert!(!ok(&[0x80], 1)); // varint cut off
                                  // An 11-byte varint, and a 10-byte one past 2^64.
        assert!(!ok(&[0xFF; 11], 1));
        let mut big = [0xFFu8; 10];
        big[9] = 0x02;
        assert!(!ok(&big, 1));
        // A literal field of 2^32 (past a u32).
        assert!(!ok(&[0x01, 0x80, 0x80, 0x80, 0x80, 0x10], 1));
        assert!(ok(&[0x01, 0xFF, 0xFF, 0xFF, 0xFF, 0x0F], 1));
    }
}
