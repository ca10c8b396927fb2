//! Little-endian encoding of arrays and of the configuration, CRC-32 and the
//! configuration fingerprint. Explicit byte-by-byte encoding: the format does not
//! depend on the host's endianness or struct layout.

use crate::encoding::{CodeInit, TsdfMode};
use crate::nn::Backend;
use crate::scene::SceneConfig;
use crate::tsdf::TsdfStorage;

/// CRC-32 table (IEEE 802.3, reflected polynomial 0xEDB88320).
const CRC_TABLE: [u32; 256] = {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
};

/// CRC-32 of `data` (the zlib / PNG checksum).
#[must_use]
pub fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c = CRC_TABLE[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8);
    }
    c ^ 0xFFFF_FFFF
}

/// A bounds-checked little-endian reader.
pub(super) struct Reader<'b> {
    buf: &'b [u8],
    pos: usize,
}

impl<'b> Reader<'b> {
    pub(super) fn new(buf: &'b [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    pub(super) fn bytes(&mut self, n: usize) -> Option<&'b [u8]> {
        let end = self.pos.checked_add(n)?;
        let s = self.buf.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }

    fn array<const N: usize>(&mut self) -> Option<[u8; N]> {
        self.bytes(N)?.try_into().ok()
    }

    pub(super) fn u8(&mut self) -> Option<u8> {
        Some(self.array::<1>()?[0])
    }

    pub(super) fn i16(&mut self) -> Option<i16> {
        Some(i16::from_le_bytes(self.array()?))
    }

    /// Whether every byte was read.
    pub(super) fn at_end(&self) -> bool {
        self.pos == self.buf.len()
    }

    pub(super) fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.array()?))
    }

    pub(super) fn i32(&mut self) -> Option<i32> {
        Some(i32::from_le_bytes(self.array()?))
    }

    pub(super) fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.array()?))
    }

    pub(super) fn f32(&mut self) -> Option<f32> {
        Some(f32::from_bits(self.u32()?))
    }

    fn bool(&mut self) -> Option<bool> {
        match self.u8()? {
            0 => Some(false),
            1 => Some(true),
            _ => None,
        }
    }

    fn usize(&mut self) -> Option<usize> {
        usize::try_from(self.u64()?).ok()
    }
}

macro_rules! array_codec {
    ($put:ident, $get:ident, $t:ty, $n:expr) => {
        /// Writes `src` little-endian into `dst` (as many as fit).
        pub(super) fn $put(dst: &mut [u8], src: &[$t]) {
            for (d, v) in dst.chunks_exact_mut($n).zip(src) {
                d.copy_from_slice(&v.to_le_bytes());
            }
        }

        array_codec!($get, $t, $n);
    };
    ($get:ident, $t:ty, $n:expr) => {
        /// Reads little-endian values from `src` into `dst` (as many as fit).
        pub(super) fn $get(src: &[u8], dst: &mut [$t]) {
            for (v, s) in dst.iter_mut().zip(src.chunks_exact($n)) {
                let mut b = [0u8; $n];
                b.copy_from_slice(s);
                *v = <$t>::from_le_bytes(b);
            }
        }
    };
}

array_codec!(put_u32s, get_u32s, u32, 4);
array_codec!(put_i32s, get_i32s, i32, 4);
// u16 arrays are only read (the dense TSDF of version 1).
array_codec!(get_u16s, u16, 2);
array_codec!(put_i16s, get_i16s, i16, 2);

/// Writes f32 bit patterns (NaN payloads included) little-endian.
pub(super) fn put_f32s(dst: &mut [u8], src: &[f32]) {
    for (d, v) in dst.chunks_exact_mut(4).zip(src) {
        d.copy_from_slice(&v.to_bits().to_le_bytes());
    }
}

/// Reads f32 bit patterns.
pub(super) fn get_f32s(src: &[u8], dst: &mut [f32]) {
    for (v, s) in dst.iter_mut().zip(src.chunks_exact(4)) {
        *v = f32::from_bits(u32::from_le_bytes([s[0], s[1], s[2], s[3]]));
    }
}

/// A byte sink: either hashing (FNV-1a 64) or writing into a slice.
trait Sink {
    fn put(&mut self, bytes: &[u8]);
}

struct Fnv(u64);

impl Sink for Fnv {
    fn put(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01B3);
        }
    }
}

struct SliceSink<'b> {
    buf: &'b mut [u8],
    pos: usize,
}

impl Sink for SliceSink<'_> {
    fn put(&mut self, bytes: &[u8]) {
        let end = self.pos.saturating_add(bytes.len()).min(self.buf.len());
        if let Some(d) = self.buf.get_mut(self.pos..end) {
            for (d, &b) in d.iter_mut().zip(bytes) {
                *d = b;
            }
        }
        self.pos = end;
    }
}

#[cfg(test)]
struct Counter(usize);

#[cfg(test)]
impl Sink for Counter {
    fn put(&mut self, bytes: &[u8]) {
        self.0 += bytes.len();
    }
}

const fn tsdf_mode_tag(m: TsdfMode) -> u8 {
    match m {
        TsdfMode::Off => 0,
        TsdfMode::Quantized => 1,
        TsdfMode::Continuous => 2,
    }
}

/// Canonical encoding of `c`: with `full`, every field (the configuration
/// section); without, only the map-defining fields (the fingerprint).
fn encode(c: &SceneConfig, full: bool, s: &mut dyn Sink) {
    let q = &c.query;
    let f = |s: &mut dyn Sink, v: f32| s.put(&v.to_bits().to_le_bytes());
    let u = |s: &mut dyn Sink, v: u32| s.put(&v.to_le_bytes());
    let w = |s: &mut dyn Sink, v: usize| s.put(&(v as u64).to_le_bytes());
    for d in 0..3 {
        f(s, q.bound.min[d]);
    }
    for d in 0..3 {
        f(s, q.bound.max[d]);
    }
    u(s, q.coord_resolution);
    s.put(&[u8::from(q.quantize_coords)]);
    u(s, q.oneblob_bins);
    u(s, q.grid.levels);
    u(s, q.grid.log2_table_size);
    u(s, q.grid.base_resolution);
    f(s, q.grid.per_level_scale);
    f(s, q.grid.init_range);
    s.put(&[u8::from(q.normalize_features), u8::from(q.use_codebook)]);
    u(s, q.codebook.codes);
    u(s, q.codebook.dim);
    s.put(&[match q.codebook.init {
        CodeInit::Bernoulli => 0,
        CodeInit::Uniform => 1,
    }]);
    f(s, q.codebook.lambda);
    s.put(&[tsdf_mode_tag(q.tsdf), u8::from(q.tsdf_tanh)]);
    u(s, q.tsdf_volume.resolution);
    f(s, q.tsdf_volume.truncation_voxels);
    s.put(&[match q.tsdf_volume.storage {
        TsdfStorage::F32 => 0,
        TsdfStorage::Fixed => 1,
    }]);
    f(s, q.tsdf_volume.empty_value);
    f(s, c.truncation);
    w(s, c.sdf_hidden);
    w(s, c.geo_features);
    w(s, c.rgb_hidden);
    if !full {
        return;
    }
    s.put(&q.seed.to_le_bytes());
    let sm = &c.sampling;
    w(s, sm.stratified);
    w(s, sm.surface);
    f(s, sm.surface_range);
    f(s, sm.near);
    f(s, sm.far);
    let l = &c.loss;
    for v in [
        l.rgb,
        l.depth,
        l.commitment,
        l.diversity,
        l.sdf,
        l.free_space,
    ] {
        f(s, v);
    }
    w(s, c.chunk_rays);
    s.put(&[match c.backend {
        Backend::Scalar => 0,
        Backend::Simd => 1,
    }]);
    s.put(&c.seed.to_le_bytes());
}

/// Bytes of the full configuration encoding.
pub(super) const CONFIG_LEN: usize = {
    // 6 f32 bound, then the fields in `encode` order.
    6 * 4
        + 4
        + 1
        + 4
        + 4 * 3
        + 4 * 2
        + 2
        + 4
        + 4
        + 1
        + 4
        + 2
        + 4
        + 4
        + 1
        + 4
        + 4
        + 8 * 3
        + 8
        + 8 * 2
        + 4 * 3
        + 4 * 6
        + 8
        + 1
        + 8
};

/// The fingerprint of a configuration: FNV-1a 64 of its map-defining fields
/// (see the module docs of [`crate::persist`]).
#[must_use]
pub fn fingerprint(config: &SceneConfig) -> u64 {
    let mut h = Fnv(0xCBF2_9CE4_8422_2325);
    encode(config, false, &mut h);
    h.0
}

/// Writes the full configuration encoding into `dst` ([`CONFIG_LEN`] bytes).
pub(super) fn put_config(c: &SceneConfig, dst: &mut [u8]) {
    encode(c, true, &mut SliceSink { buf: dst, pos: 0 });
}

/// Length check of the constant (used by a unit test).
#[cfg(test)]
fn config_len(c: &SceneConfig) -> usize {
    let mut n = Counter(0);
    encode(c, true, &mut n);
    n.0
}

/// Decodes a full configuration encoding (`None` on any invalid tag).
pub(super) fn get_config(src: &[u8]) -> Option<SceneConfig> {
    let mut r = Reader::new(src);
    let mut c = SceneConfig::default();
    let q = &mut c.query;
    for d in 0..3 {
        q.bound.min[d] = r.f32()?;
    }
    for d in 0..3 {
        q.bound.max[d] = r.f32()?;
    }
    q.coord_resolution = r.u32()?;
    q.quantize_coords = r.bool()?;
    q.oneblob_bins = r.u32()?;
    q.grid.levels = r.u32()?;
    q.grid.log2_table_size = r.u32()?;
    q.grid.base_resolution = r.u32()?;
    q.grid.per_level_scale = r.f32()?;
    q.grid.init_range = r.f32()?;
    q.normalize_features = r.bool()?;
    q.use_codebook = r.bool()?;
    q.codebook.codes = r.u32()?;
    q.codebook.dim = r.u32()?;
    q.codebook.init = match r.u8()? {
        0 => CodeInit::Bernoulli,
        1 => CodeInit::Uniform,
        _ => return None,
    };
    q.codebook.lambda = r.f32()?;
    q.tsdf = match r.u8()? {
        0 => TsdfMode::Off,
        1 => TsdfMode::Quantized,
        2 => TsdfMode::Continuous,
        _ => return None,
    };
    q.tsdf_tanh = r.bool()?;
    q.tsdf_volume.resolution = r.u32()?;
    q.tsdf_volume.truncation_voxels = r.f32()?;
    q.tsdf_volume.storage = match r.u8()? {
        0 => TsdfStorage::F32,
        1 => TsdfStorage::Fixed,
        _ => return None,
    };
    q.tsdf_volume.empty_value = r.f32()?;
    c.truncation = r.f32()?;
    c.sdf_hidden = r.usize()?;
    c.geo_features = r.usize()?;
    c.rgb_hidden = r.usize()?;
    c.query.seed = r.u64()?;
    c.sampling.stratified = r.usize()?;
    c.sampling.surface = r.usize()?;
    c.sampling.surface_range = r.f32()?;
    c.sampling.near = r.f32()?;
    c.sampling.far = r.f32()?;
    let l = &mut c.loss;
    l.rgb = r.f32()?;
    l.depth = r.f32()?;
    l.commitment = r.f32()?;
    l.diversity = r.f32()?;
    l.sdf = r.f32()?;
    l.free_space = r.f32()?;
    c.chunk_rays = r.usize()?;
    c.backend = match r.u8()? {
        0 => Backend::Scalar,
        1 => Backend::Simd,
        _ => return None,
    };
    c.seed = r.u64()?;
    Some(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_reference_and_config_round_trip() {
        // The CRC-32 check value of "123456789".
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        let mut c = SceneConfig::default();
        c.query.tsdf = TsdfMode::Continuous;
        c.backend = Backend::Scalar;
        c.chunk_rays = 7;
        assert_eq!(config_len(&c), CONFIG_LEN);
        let mut buf = [0u8; CONFIG_LEN];
        put_config(&c, &mut buf);
        assert_eq!(get_config(&buf), Some(c));
        // Execution settings do not change the fingerprint; shapes do.
        let mut d = c;
        d.chunk_rays = 12;
        d.seed = 99;
        assert_eq!(fingerprint(&c), fingerprint(&d));
        d.sdf_hidden = 16;
        assert_ne!(fingerprint(&c), fingerprint(&d));
        buf[28] = 7; // the quantize_coords flag: not a bool
        assert_eq!(get_config(&buf), None);
    }
}
