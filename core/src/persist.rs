//! Map serialisation (issue 7): a trained [`SceneModel`] (and optionally its
//! [`FixedSceneMap`]) to bytes in a caller buffer, and back.
//!
//! # API (all allocation-free; the C ABI wraps exactly these)
//! - [`serialized_len`]`(&model, Option<&fixed>) -> usize`: bytes [`serialize`] writes.
//! - [`serialize`]`(&model, Option<&fixed>, &mut [u8]) -> Result<usize, PersistError>`.
//! - [`restore`]`(&[u8], &mut model) -> Result<(), PersistError>`: into a model
//!   created from the same configuration (checked by fingerprint).
//! - [`restore_fixed`]`(&[u8], &mut fixed) -> Result<(), PersistError>`: the
//!   optional fixed-point section into a [`FixedSceneMap`] of the same configuration.
//! - [`read_config`]`(&[u8]) -> Result<SceneConfig, PersistError>`: the
//!   configuration stored in the file (to create the model to restore into).
//! - [`inspect`]`(&[u8]) -> Result<MapInfo, PersistError>`: header facts.
//! - [`fingerprint`]`(&config) -> u64`.
//!
//! Restores validate the *whole* buffer (length, magic, version, checksum,
//! fingerprint, section table, every section length, the TSDF's coding,
//! fixed-point parameters) before writing anything, so a rejected buffer leaves
//! the target untouched.
//! No input bytes can make them read or write out of bounds or panic.
//!
//! # Format, version 2 (all integers little-endian, floats as their IEEE bits)
//! ```text
//! 0   magic  "QQSLAMAP"                       8 bytes
//! 8   format version (2)                      u32
//! 12  section count S (1..=32)                u32
//! 16  configuration fingerprint (FNV-1a 64)   u64
//! 24  total length in bytes, checksum incl.   u64
//! 32  section table: S x { kind u32, reserved u32 = 0, offset u64, length u64 }
//! ..  section payloads, contiguous, in table order, starting right after the table
//! end-4  CRC-32 (IEEE 802.3, reflected) of every byte before it   u32
//! ```
//! Section kinds ([`section`]): the configuration, `f_s` and `f_c` parameters
//! (f32), the hash table (f32), the codes (f32), code usage counts (u32), the TSDF
//! volume as stored (f32 sums + counts, or i32 sums + u16 counts + i16 averages),
//! run-length coded so that unobserved space costs next to nothing (format in
//! `persist/rle.rs`), and optionally the fixed-point map (whose TSDF points at
//! the model's averages when it is a copy of them). Unknown kinds are skipped
//! (covered by the checksum), so a later version can add sections without
//! breaking readers.
//! The hash table and the networks are stored whole: entries still at their
//! random initial values are part of the map.
//!
//! Version 1 (read, not written) differs only in the TSDF: dense sections
//! (`TSDF_F32`, `TSDF_FIXED`, `FIXED_MAP` with `i16 x vertices`) instead of
//! `TSDF_F32_RLE`, `TSDF_FIXED_RLE` and `FIXED_MAP_V2`.
//!
//! The fingerprint hashes every configuration field that shapes the stored
//! tensors or changes what a query returns (the query configuration without its
//! seed, the truncation and the network widths); training and execution
//! settings (loss weights, sampling, chunk size, kernel backend, seeds) may differ.

mod codec;
mod fixed_section;
mod rle;

use crate::fixed_map::FixedSceneMap;
use crate::scene::{SceneConfig, SceneModel};
use crate::tsdf::{TsdfData, TsdfDataMut};
use codec::{crc32, put_f32s, put_u32s, Reader};
use core::fmt;

pub use codec::fingerprint;

/// File magic.
pub const MAGIC: [u8; 8] = *b"QQSLAMAP";
/// Format version written.
pub const VERSION: u32 = 2;
/// Oldest format version read.
pub const MIN_VERSION: u32 = 1;
/// Header bytes before the section table.
pub const HEADER_LEN: usize = 32;
/// Bytes per section table entry.
pub const ENTRY_LEN: usize = 24;
/// Most sections a file may have.
pub const MAX_SECTIONS: usize = 32;

/// Section kinds.
pub mod section {
    /// The full scene configuration (canonical encoding).
    pub const CONFIG: u32 = 1;
    /// `f_s` parameters, f32.
    pub const SDF_PARAMS: u32 = 2;
    /// `f_c` parameters, f32.
    pub const RGB_PARAMS: u32 = 3;
    /// Hash table, f32.
    pub const GRID_TABLE: u32 = 4;
    /// Codes, f32.
    pub const CODES: u32 = 5;
    /// Code usage counts, u32.
    pub const CODE_USAGE: u32 = 6;
    /// Version 1: TSDF with f32 storage, dense: sums then counts.
    pub const TSDF_F32: u32 = 7;
    /// Version 1: TSDF with fixed storage, dense: i32 sums, u16 counts, i16 averages.
    pub const TSDF_FIXED: u32 = 8;
    /// TSDF with fixed storage, run-length coded.
    pub const TSDF_FIXED_RLE: u32 = 9;
    /// TSDF with f32 storage, run-length coded.
    pub const TSDF_F32_RLE: u32 = 10;
    /// Version 1: the fixed-point map, with a dense TSDF.
    pub const FIXED_MAP: u32 = 16;
    /// The fixed-point map, with a run-length coded (or shared) TSDF.
    pub const FIXED_MAP_V2: u32 = 17;
}

/// Why serialisation or a restore was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum PersistError {
    /// The output buffer is smaller than [`serialized_len`].
    BufferTooSmall {
        /// Bytes needed.
        needed: usize,
        /// Bytes given.
        got: usize,
    },
    /// The input ends before its header or its stated length.
    Truncated,
    /// The input continues past its stated length.
    TrailingData,
    /// The input does not start with [`MAGIC`].
    BadMagic,
    /// The format version is not in [`MIN_VERSION`]`..=`[`VERSION`].
    UnsupportedVersion(u32),
    /// The CRC-32 does not match the contents.
    BadChecksum,
    /// The map was made with a different configuration.
    WrongFingerprint {
        /// Fingerprint of the target's configuration.
        expected: u64,
        /// Fingerprint in the file.
        found: u64,
    },
    /// The section table is inconsistent (count, reserved field, offsets, overlap,
    /// duplicates, or not covering the payload exactly).
    BadSectionTable,
    /// A section's length differs from what the target needs.
    SectionLength {
        /// Section kind.
        kind: u32,
    },
    /// A required section is absent.
    MissingSection {
        /// Section kind.
        kind: u32,
    },
    /// A section's contents are invalid (bad configuration encoding, or
    /// fixed-point parameters that would overflow).
    BadSection {
        /// Section kind.
        kind: u32,
    },
    /// The fixed-point map passed to [`serialize`] has another configuration.
    FixedMismatch,
}

impl fmt::Display for PersistError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BufferTooSmall { needed, got } => {
                write!(f, "map buffer too small: {needed} bytes needed, {got} given")
            }
            Self::Truncated => f.write_str("map data is truncated"),
            Self::TrailingData => f.write_str("map data continues past its stated length"),
            Self::BadMagic => f.write_str("not a qqslam map (bad magic)"),
            Self::UnsupportedVersion(v) => {
                write!(
                    f,
                    "map format version {v} is not supported (this build reads versions {MIN_VERSION} to {VERSION})"
                )
            }
            Self::BadChecksum => f.write_str("map checksum mismatch (corrupted data)"),
            Self::WrongFingerprint { expected, found } => write!(
                f,
                "map was made with another configuration (fingerprint {found:016x}, model {expected:016x})"
            ),
            Self::BadSectionTable => f.write_str("map section table is inconsistent"),
            Self::SectionLength { kind } => {
                write!(f, "map section {kind} has the wrong length for this model")
            }
            Self::MissingSection { kind } => write!(f, "map has no section {kind}"),
            Self::BadSection { kind } => write!(f, "map section {kind} has invalid contents"),
            Self::FixedMismatch => {
                f.write_str("fixed-point map and scene model have different configurations")
            }
        }
    }
}

impl core::error::Error for PersistError {}

/// What [`inspect`] reports about a valid buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct MapInfo {
    /// Format version.
    pub version: u32,
    /// Configuration fingerprint.
    pub fingerprint: u64,
    /// Total bytes.
    pub total_len: usize,
    /// Sections.
    pub sections: usize,
    /// Whether a fixed-point map section is present.
    pub has_fixed: bool,
}

/// One section: kind and byte range.
#[derive(Clone, Copy, Debug, Default)]
struct Entry {
    kind: u32,
    offset: usize,
    len: usize,
}

/// A validated buffer.
struct Parsed<'b> {
    buf: &'b [u8],
    version: u32,
    fingerprint: u64,
    entries: [Entry; MAX_SECTIONS],
    count: usize,
}

impl<'b> Parsed<'b> {
    fn section(&self, kind: u32) -> Option<&'b [u8]> {
        self.entries
            .iter()
            .take(self.count)
            .find(|e| e.kind == kind)
            .and_then(|e| self.buf.get(e.offset..e.offset + e.len))
    }

    fn require(&self, kind: u32, len: usize) -> Result<&'b [u8], PersistError> {
        let s = self
            .section(kind)
            .ok_or(PersistError::MissingSection { kind })?;
        if s.len() != len {
            return Err(PersistError::SectionLength { kind });
        }
        Ok(s)
    }
}

/// Checks everything that does not depend on the target: header, checksum, table.
fn parse(buf: &[u8]) -> Result<Parsed<'_>, PersistError> {
    let mut r = Reader::new(buf);
    let head = r.bytes(HEADER_LEN).ok_or(PersistError::Truncated)?;
    if head.get(..8) != Some(&MAGIC[..]) {
        return Err(PersistError::BadMagic);
    }
    let mut h = Reader::new(head);
    h.bytes(8);
    let version = h.u32().ok_or(PersistError::Truncated)?;
    if !(MIN_VERSION..=VERSION).contains(&version) {
        return Err(PersistError::UnsupportedVersion(version));
    }
    let count = h.u32().ok_or(PersistError::Truncated)? as usize;
    let fp = h.u64().ok_or(PersistError::Truncated)?;
    let total = h.u64().ok_or(PersistError::Truncated)?;
    let total = usize::try_from(total).map_err(|_| PersistError::Truncated)?;
    if total > buf.len() {
        return Err(PersistError::Truncated);
    }
    if total < buf.len() {
        return Err(PersistError::TrailingData);
    }
    if total < HEADER_LEN + 4 {
        return Err(PersistError::BadSectionTable);
    }
    let body = total - 4;
    let stored = u32::from_le_bytes(
        buf.get(body..total)
            .and_then(|s| s.try_into().ok())
            .ok_or(PersistError::Truncated)?,
    );
    if crc32(buf.get(..body).ok_or(PersistError::Truncated)?) != stored {
        return Err(PersistError::BadChecksum);
    }
    if count == 0 || count > MAX_SECTIONS {
        return Err(PersistError::BadSectionTable);
    }
    let table_end = HEADER_LEN + count * ENTRY_LEN;
    if table_end > body {
        return Err(PersistError::BadSectionTable);
    }
    let mut entries = [Entry::default(); MAX_SECTIONS];
    let table = buf
        .get(HEADER_LEN..table_end)
        .ok_or(PersistError::BadSectionTable)?;
    let mut t = Reader::new(table);
    let mut next = table_end;
    for i in 0..count {
        let kind = t.u32().ok_or(PersistError::BadSectionTable)?;
        let reserved = t.u32().ok_or(PersistError::BadSectionTable)?;
        let offset = t.u64().ok_or(PersistError::BadSectionTable)?;
        let len = t.u64().ok_or(PersistError::BadSectionTable)?;
        let (Ok(offset), Ok(len)) = (usize::try_from(offset), usize::try_from(len)) else {
            return Err(PersistError::BadSectionTable);
        };
        let end = offset
            .checked_add(len)
            .ok_or(PersistError::BadSectionTable)?;
        if reserved != 0 || offset != next || end > body {
            return Err(PersistError::BadSectionTable);
        }
        if entries[..i].iter().any(|e| e.kind == kind) {
            return Err(PersistError::BadSectionTable);
        }
        entries[i] = Entry { kind, offset, len };
        next = end;
    }
    if next != body {
        return Err(PersistError::BadSectionTable);
    }
    Ok(Parsed {
        buf,
        version,
        fingerprint: fp,
        entries,
        count,
    })
}

/// Byte lengths of the model's fixed-length sections, in file order.
fn fixed_sections(model: &SceneModel<'_>) -> [(u32, usize); 6] {
    let enc = model.encoder();
    [
        (section::CONFIG, codec::CONFIG_LEN),
        (section::SDF_PARAMS, 4 * model.sdf_params().len()),
        (section::RGB_PARAMS, 4 * model.rgb_params().len()),
        (section::GRID_TABLE, 4 * enc.grid().table().len()),
        (section::CODES, 4 * enc.codebook().codes().len()),
        (section::CODE_USAGE, 4 * enc.codebook().usage().len()),
    ]
}

/// The TSDF section kind of `model`'s storage in a file of `version`, and its
/// length in version 1 (fixed).
fn tsdf_kind(model: &SceneModel<'_>, version: u32) -> (u32, usize) {
    match (model.tsdf().data(), version) {
        (TsdfData::F32 { sum, count }, 1) => (section::TSDF_F32, 4 * (sum.len() + count.len())),
        (TsdfData::Fixed { sum, count, value }, 1) => (
            section::TSDF_FIXED,
            4 * sum.len() + 2 * count.len() + 2 * value.len(),
        ),
        (TsdfData::F32 { .. }, _) => (section::TSDF_F32_RLE, 0),
        (TsdfData::Fixed { .. }, _) => (section::TSDF_FIXED_RLE, 0),
    }
}

/// Whether `fixed`'s TSDF is exactly the averages of `model`'s (fixed storage),
/// so that its section can point at the model's instead of repeating them.
fn shares_tsdf(model: &SceneModel<'_>, fixed: &FixedSceneMap<'_>) -> bool {
    match model.tsdf().data() {
        TsdfData::Fixed { value, .. } => !value.is_empty() && value == fixed.tsdf(),
        TsdfData::F32 { .. } => false,
    }
}

/// Section kinds and lengths of a file, in order, with their count and the total.
struct Layout {
    table: [(u32, usize); MAX_SECTIONS],
    count: usize,
    total: usize,
    shared: bool,
}

fn layout(model: &SceneModel<'_>, fixed: Option<&FixedSceneMap<'_>>) -> Layout {
    let mut table = [(0u32, 0usize); MAX_SECTIONS];
    let secs = fixed_sections(model);
    table[..secs.len()].copy_from_slice(&secs);
    let mut count = secs.len();
    table[count] = (tsdf_kind(model, VERSION).0, rle::volume_len(model.tsdf()));
    count += 1;
    let mut shared = false;
    if let Some(f) = fixed {
        shared = shares_tsdf(model, f);
        table[count] = (section::FIXED_MAP_V2, fixed_section::len(f, shared));
        count += 1;
    }
    let payload = table[..count]
        .iter()
        .fold(0usize, |a, s| a.saturating_add(s.1));
    let total = (HEADER_LEN + count * ENTRY_LEN)
        .saturating_add(payload)
        .saturating_add(4);
    Layout {
        table,
        count,
        total,
        shared,
    }
}

/// Bytes [`serialize`] writes for `model` (and `fixed`, if given); saturates.
/// It depends on the TSDF's contents (run-length coded), so ask again after
/// fusing more frames.
#[must_use]
pub fn serialized_len(model: &SceneModel<'_>, fixed: Option<&FixedSceneMap<'_>>) -> usize {
    layout(model, fixed).total
}

/// Writes `model` (and `fixed`) into `out`; returns the bytes written
/// ([`serialized_len`]). `fixed` must have been made from the model's configuration.
pub fn serialize(
    model: &SceneModel<'_>,
    fixed: Option<&FixedSceneMap<'_>>,
    out: &mut [u8],
) -> Result<usize, PersistError> {
    if let Some(f) = fixed {
        if fingerprint(f.config()) != fingerprint(model.config()) {
            return Err(PersistError::FixedMismatch);
        }
    }
    let lay = layout(model, fixed);
    let total = lay.total;
    let too_small = PersistError::BufferTooSmall {
        needed: total,
        got: out.len(),
    };
    // `total` is the header, the table, every section and the checksum (or
    // saturated, then too large for any buffer): the splits below cannot fail,
    // they only keep the writes free of panic paths.
    let out = out.get_mut(..total).ok_or(too_small)?;
    let (body, crc_out) = out.split_last_chunk_mut::<4>().ok_or(too_small)?;
    let (header, rest) = body
        .split_first_chunk_mut::<HEADER_LEN>()
        .ok_or(too_small)?;
    let count = lay.count;
    let table_len = count * ENTRY_LEN;
    let (table, mut payload) = rest.split_at_mut_checked(table_len).ok_or(too_small)?;
    header[..8].copy_from_slice(&MAGIC);
    header[8..12].copy_from_slice(&VERSION.to_le_bytes());
    header[12..16].copy_from_slice(&(count as u32).to_le_bytes());
    header[16..24].copy_from_slice(&fingerprint(model.config()).to_le_bytes());
    header[24..32].copy_from_slice(&(total as u64).to_le_bytes());
    let mut offset = HEADER_LEN + table_len;
    let entries = table.chunks_exact_mut(ENTRY_LEN).zip(&lay.table);
    for (e, &(kind, len)) in entries.take(count) {
        let e: &mut [u8; ENTRY_LEN] = e.try_into().map_err(|_| too_small)?;
        e[..4].copy_from_slice(&kind.to_le_bytes());
        e[4..8].fill(0);
        e[8..16].copy_from_slice(&(offset as u64).to_le_bytes());
        e[16..24].copy_from_slice(&(len as u64).to_le_bytes());
        let (dst, rest) = payload.split_at_mut_checked(len).ok_or(too_small)?;
        payload = rest;
        write_section(model, fixed, lay.shared, kind, dst);
        offset += len;
    }
    *crc_out = crc32(body).to_le_bytes();
    Ok(total)
}

fn write_section(
    model: &SceneModel<'_>,
    fixed: Option<&FixedSceneMap<'_>>,
    shared: bool,
    kind: u32,
    dst: &mut [u8],
) {
    let enc = model.encoder();
    match kind {
        section::CONFIG => codec::put_config(model.config(), dst),
        section::SDF_PARAMS => put_f32s(dst, model.sdf_params()),
        section::RGB_PARAMS => put_f32s(dst, model.rgb_params()),
        section::GRID_TABLE => put_f32s(dst, enc.grid().table()),
        section::CODES => put_f32s(dst, enc.codebook().codes()),
        section::CODE_USAGE => put_u32s(dst, enc.codebook().usage()),
        section::TSDF_F32_RLE | section::TSDF_FIXED_RLE => rle::write_volume(model.tsdf(), dst),
        section::FIXED_MAP_V2 => {
            if let Some(f) = fixed {
                fixed_section::write(f, shared, dst);
            }
        }
        _ => {}
    }
}

/// The fixed-point map's section kind in a file of `version`.
const fn fixed_kind(version: u32) -> u32 {
    if version == 1 {
        section::FIXED_MAP
    } else {
        section::FIXED_MAP_V2
    }
}

/// Header facts of a valid buffer (checksum and table checked).
pub fn inspect(buf: &[u8]) -> Result<MapInfo, PersistError> {
    let p = parse(buf)?;
    Ok(MapInfo {
        version: p.version,
        fingerprint: p.fingerprint,
        total_len: buf.len(),
        sections: p.count,
        has_fixed: p.section(fixed_kind(p.version)).is_some(),
    })
}

/// The configuration stored in the buffer.
pub fn read_config(buf: &[u8]) -> Result<SceneConfig, PersistError> {
    let p = parse(buf)?;
    let kind = section::CONFIG;
    let s = p.require(kind, codec::CONFIG_LEN)?;
    let c = codec::get_config(s).ok_or(PersistError::BadSection { kind })?;
    if c.validate().is_err() || fingerprint(&c) != p.fingerprint {
        return Err(PersistError::BadSection { kind });
    }
    Ok(c)
}

fn check_fingerprint(p: &Parsed<'_>, config: &SceneConfig) -> Result<(), PersistError> {
    let expected = fingerprint(config);
    if p.fingerprint != expected {
        return Err(PersistError::WrongFingerprint {
            expected,
            found: p.fingerprint,
        });
    }
    Ok(())
}

/// Restores `model` (created from the same configuration) from `buf` (format
/// version 1 or 2). Nothing is written unless the whole buffer is valid.
pub fn restore(buf: &[u8], model: &mut SceneModel<'_>) -> Result<(), PersistError> {
    let p = parse(buf)?;
    check_fingerprint(&p, model.config())?;
    let secs = fixed_sections(model);
    let mut data: [&[u8]; 6] = [&[]; 6];
    for (d, &(kind, len)) in data.iter_mut().zip(secs.iter()) {
        *d = p.require(kind, len)?;
    }
    let (kind, dense_len) = tsdf_kind(model, p.version);
    let tsdf = if p.version == 1 {
        p.require(kind, dense_len)?
    } else {
        let s = p
            .section(kind)
            .ok_or(PersistError::MissingSection { kind })?;
        rle::check_volume(s, model.tsdf()).ok_or(PersistError::BadSection { kind })?;
        s
    };
    // Validated: from here on nothing can fail.
    let [_, sdf, rgb, table, codes, usage] = data;
    codec::get_f32s(sdf, model.sdf_params_mut());
    codec::get_f32s(rgb, model.rgb_params_mut());
    let enc = model.encoder_mut();
    codec::get_f32s(table, enc.grid_mut().table_mut());
    codec::get_f32s(codes, enc.codebook_mut().codes_mut());
    codec::get_u32s(usage, enc.codebook_mut().usage_mut());
    if p.version != 1 {
        let _ = rle::read_volume(tsdf, model.tsdf_mut());
        return Ok(());
    }
    // `require` checked the section is exactly the dense length, so the
    // checked splits always succeed.
    match model.tsdf_mut().data_mut() {
        TsdfDataMut::F32 { sum, count } => {
            if let Some((a, b)) = tsdf.split_at_checked(4 * sum.len()) {
                codec::get_f32s(a, sum);
                codec::get_f32s(b, count);
            }
        }
        TsdfDataMut::Fixed { sum, count, value } => {
            let a_rest = tsdf.split_at_checked(4 * sum.len());
            let Some((a, rest)) = a_rest else {
                return Ok(());
            };
            if let Some((b, c)) = rest.split_at_checked(2 * count.len()) {
                codec::get_i32s(a, sum);
                codec::get_u16s(b, count);
                codec::get_i16s(c, value);
            }
        }
    }
    Ok(())
}

/// Restores the fixed-point section of `buf` (format version 1 or 2) into `map`
/// (created from the same configuration). Nothing is written unless the whole
/// buffer is valid.
pub fn restore_fixed(buf: &[u8], map: &mut FixedSceneMap<'_>) -> Result<(), PersistError> {
    let p = parse(buf)?;
    check_fingerprint(&p, map.config())?;
    if p.version == 1 {
        let kind = section::FIXED_MAP;
        let s = p.require(kind, fixed_section::len_v1(map))?;
        fixed_section::validate_v1(map, s).ok_or(PersistError::BadSection { kind })?;
        fixed_section::read_v1(map, s);
        return Ok(());
    }
    let kind = section::FIXED_MAP_V2;
    let s = p
        .section(kind)
        .ok_or(PersistError::MissingSection { kind })?;
    let bad = PersistError::BadSection { kind };
    let shared = if fixed_section::shares_tsdf(map, s).ok_or(bad)? {
        let k = section::TSDF_FIXED_RLE;
        Some(
            p.section(k)
                .ok_or(PersistError::MissingSection { kind: k })?,
        )
    } else {
        None
    };
    fixed_section::validate(map, s, shared).ok_or(bad)?;
    fixed_section::read(map, s, shared);
    Ok(())
}
