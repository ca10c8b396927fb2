//! The TSDF prior volume (METHOD.md step 5): a dense grid of truncated signed
//! distances over the scene bound, fused projectively from depth images with
//! camera poses, re-fusable with refined poses, sampled trilinearly.
//!
//! **Grid.** `resolution^3` vertices; vertex `(i, j, k)` sits at normalised
//! coordinate `(i, j, k) / (resolution - 1)` of the bound, stored at
//! `i + res * (j + res * k)`. The voxel size on axis `d` is
//! `extent_d / (resolution - 1)`; the truncation distance is
//! `truncation_voxels * max_d voxel_d`.
//!
//! **Values.** A frame contributes to vertex `x` (camera point `x_c`) if `x_c`
//! projects (nearest pixel) onto a valid depth `D` with `D - z >= -trunc`; its
//! value is `min((D - z) / trunc, 1)` in `[-1, 1]` (positive in front of the
//! surface), weight 1. Each vertex stores the *sum* of its contributions and
//! their count, and the TSDF is `sum / count` (`empty_value`, default 1, where
//! nothing was fused). Removing a frame subtracts exactly the contribution it
//! added, so re-fusing with a refined pose (`refuse`) equals fusing with that
//! pose from scratch: bit-exactly with [`TsdfStorage::Fixed`] (integer sums of
//! values quantised to 1/32767), up to f32 rounding of the sums with
//! [`TsdfStorage::F32`].

use core::fmt;

use crate::arena::{Arena, ArenaPlan};
use crate::camera::{DepthView, Intrinsics, Pose};
use crate::error::{check_len, copy_exact, ArenaError, ShapeError};
use crate::geometry::SceneBound;
use crate::math;
use crate::render::rays::{soa_rows, soa_rows_mut};
use crate::simd;
use glam::Vec3;
use wide::f32x8;

/// Scale of the fixed-point values: `+-1` is stored as `+-32767`.
pub const FIXED_ONE: f32 = 32_767.0;

/// A value in `[-1, 1]` as i16 fixed point (`x * 32767`, rounded).
#[inline]
fn quantize(x: f32) -> i16 {
    math::round(x.clamp(-1.0, 1.0) * FIXED_ONE) as i16
}

/// `round(sum / count)` in exact integer arithmetic (ties away from zero).
#[inline]
pub(crate) fn average_q(sum: i32, count: u16) -> i16 {
    let (s, c) = (i64::from(sum), i64::from(count.max(1)));
    let q = if s >= 0 {
        (2 * s + c) / (2 * c)
    } else {
        -((-2 * s + c) / (2 * c))
    };
    q.clamp(-32_767, 32_767) as i16
}

/// How the per-vertex sums are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum TsdfStorage {
    /// f32 sum + f32 count (8 bytes per vertex).
    F32,
    /// i32 sum of i16-quantised values + u16 count, plus the i16 average the
    /// lookups read (8 bytes per vertex); exact re-fusion; at most 65 535 frames
    /// per vertex (further frames are skipped and counted as saturated).
    Fixed,
}

/// TSDF volume parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TsdfConfig {
    /// Vertices per axis (256).
    pub resolution: u32,
    /// Truncation distance in voxels (10).
    pub truncation_voxels: f32,
    /// Storage of the sums.
    pub storage: TsdfStorage,
    /// Value where nothing was fused (1: free / unknown).
    pub empty_value: f32,
}

impl Default for TsdfConfig {
    fn default() -> Self {
        Self {
            resolution: 256,
            truncation_voxels: 10.0,
            storage: TsdfStorage::Fixed,
            empty_value: 1.0,
        }
    }
}

impl TsdfConfig {
    /// Number of vertices, `resolution^3` (saturating).
    #[must_use]
    pub fn voxel_count(&self) -> usize {
        let r = self.resolution as usize;
        r.saturating_mul(r).saturating_mul(r)
    }

    /// The empty value as fixed storage holds it (`+-1 = +-32767`).
    #[must_use]
    pub(crate) fn empty_fixed(&self) -> i16 {
        quantize(self.empty_value)
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), TsdfError> {
        let ok = (2..=2048).contains(&self.resolution)
            && self.truncation_voxels.is_finite()
            && self.truncation_voxels > 0.0
            && self.empty_value.is_finite()
            && self.empty_value.abs() <= 1.0;
        if !ok {
            return Err(TsdfError::BadConfig);
        }
        Ok(())
    }
}

/// Why a TSDF operation was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum TsdfError {
    /// Configuration out of range.
    BadConfig,
    /// The bound is empty or not finite.
    BadBound,
    /// Depth image and intrinsics disagree in size.
    ImageMismatch,
    /// The pose is not finite.
    BadPose,
    /// A buffer has the wrong length.
    Shape(ShapeError),
    /// Not enough arena memory.
    Arena(ArenaError),
}

impl fmt::Display for TsdfError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadConfig => f.write_str("TSDF configuration out of range"),
            Self::BadBound => f.write_str("TSDF bound must be finite and non-empty"),
            Self::ImageMismatch => f.write_str("depth image size differs from the intrinsics"),
            Self::BadPose => f.write_str("pose is not finite"),
            Self::Shape(e) => write!(f, "TSDF buffer: {e}"),
            Self::Arena(e) => write!(f, "TSDF memory: {e}"),
        }
    }
}

impl core::error::Error for TsdfError {}

impl From<ShapeError> for TsdfError {
    fn from(e: ShapeError) -> Self {
        Self::Shape(e)
    }
}

impl From<ArenaError> for TsdfError {
    fn from(e: ArenaError) -> Self {
        Self::Arena(e)
    }
}

/// What one fusion pass did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct FuseStats {
    /// Vertices visited (on the parts of the frustum box's rows that can
    /// project into the image in front of the camera).
    pub visited: u64,
    /// Vertices that received (or lost) a contribution.
    pub updated: u64,
    /// Contributions skipped because a count would overflow (or underflow).
    pub saturated: u64,
}

#[derive(Debug)]
enum Storage<'a> {
    F32 {
        sum: &'a mut [f32],
        count: &'a mut [f32],
    },
    Fixed {
        sum: &'a mut [i32],
        count: &'a mut [u16],
        /// `round(sum / count)` (or the empty value), kept in step with the sums so
        /// that lookups touch 2 bytes per vertex.
        value: &'a mut [i16],
    },
}

impl Storage<'_> {
    /// The same storage, borrowed for a shorter time.
    fn reborrow(&mut self) -> Storage<'_> {
        match self {
            Storage::F32 { sum, count } => Storage::F32 { sum, count },
            Storage::Fixed { sum, count, value } => Storage::Fixed { sum, count, value },
        }
    }
}

impl<'a> Storage<'a> {
    /// Vertices `[0, mid)` and `[mid, ..)` (`mid` capped at the length).
    fn split_at(self, mid: usize) -> (Storage<'a>, Storage<'a>) {
        fn cut<T>(v: &mut [T], mid: usize) -> (&mut [T], &mut [T]) {
            let mid = mid.min(v.len());
            v.split_at_mut_checked(mid).unwrap_or_default()
        }
        match self {
            Storage::F32 { sum, count } => {
                let (s0, s1) = cut(sum, mid);
                let (c0, c1) = cut(count, mid);
                (
                    Storage::F32 { sum: s0, count: c0 },
                    Storage::F32 { sum: s1, count: c1 },
                )
            }
            Storage::Fixed { sum, count, value } => {
                let (s0, s1) = cut(sum, mid);
                let (c0, c1) = cut(count, mid);
                let (v0, v1) = cut(value, mid);
                (
                    Storage::Fixed {
                        sum: s0,
                        count: c0,
                        value: v0,
                    },
                    Storage::Fixed {
                        sum: s1,
                        count: c1,
                        value: v1,
                    },
                )
            }
        }
    }

    /// This storage, leaving an empty one of the same kind behind.
    fn take(&mut self) -> Storage<'a> {
        let empty = match self {
            Storage::F32 { .. } => Storage::F32 {
                sum: &mut [],
                count: &mut [],
            },
            Storage::Fixed { .. } => Storage::Fixed {
                sum: &mut [],
                count: &mut [],
                value: &mut [],
            },
        };
        core::mem::replace(self, empty)
    }
}

/// The raw per-vertex storage of a volume (what [`TsdfVolume::data`] exposes), for
/// serialisation; vertex `(i, j, k)` is element `i + res * (j + res * k)`.
#[derive(Clone, Copy, Debug)]
pub enum TsdfData<'s> {
    /// [`TsdfStorage::F32`]: sums and counts.
    F32 {
        /// Sum of the contributions.
        sum: &'s [f32],
        /// Number of contributions.
        count: &'s [f32],
    },
    /// [`TsdfStorage::Fixed`]: i32 sums, u16 counts and the i16 averages lookups read.
    Fixed {
        /// Sum of the quantised contributions.
        sum: &'s [i32],
        /// Number of contributions.
        count: &'s [u16],
        /// `round(sum / count)` (the empty value where `count == 0`), `+-1 = +-32767`.
        value: &'s [i16],
    },
}

/// Mutable raw storage ([`TsdfVolume::data_mut`]), for restoring a serialised volume.
#[derive(Debug)]
pub enum TsdfDataMut<'s> {
    /// [`TsdfStorage::F32`].
    F32 {
        /// Sums.
        sum: &'s mut [f32],
        /// Counts.
        count: &'s mut [f32],
    },
    /// [`TsdfStorage::Fixed`].
    Fixed {
        /// Sums.
        sum: &'s mut [i32],
        /// Counts.
        count: &'s mut [u16],
        /// Averages.
        value: &'s mut [i16],
    },
}

/// A dense TSDF volume over a scene bound, in arena memory.
#[derive(Debug)]
pub struct TsdfVolume<'a> {
    config: TsdfConfig,
    bound: SceneBound,
    voxel: [f32; 3],
    trunc: f32,
    storage: Storage<'a>,
}

impl<'a> TsdfVolume<'a> {
    /// Arena memory of a volume with `config`.
    #[must_use]
    pub fn plan(config: &TsdfConfig) -> ArenaPlan {
        let n = config.voxel_count();
        match config.storage {
            TsdfStorage::F32 => ArenaPlan::new().with::<f32>(n).with::<f32>(n),
            TsdfStorage::Fixed => ArenaPlan::new()
                .with::<i32>(n)
                .with::<u16>(n)
                .with::<i16>(n),
        }
    }

    /// An empty volume over `bound`.
    pub fn new(
        config: TsdfConfig,
        bound: SceneBound,
        arena: &mut Arena<'a>,
    ) -> Result<Self, TsdfError> {
        config.validate()?;
        if !bound.is_valid() {
            return Err(TsdfError::BadBound);
        }
        let n = config.voxel_count();
        let storage = match config.storage {
            TsdfStorage::F32 => Storage::F32 {
                sum: arena.alloc::<f32>(n)?,
                count: arena.alloc::<f32>(n)?,
            },
            TsdfStorage::Fixed => Storage::Fixed {
                sum: arena.alloc::<i32>(n)?,
                count: arena.alloc::<u16>(n)?,
                value: arena.alloc_filled::<i16>(n, quantize(config.empty_value))?,
            },
        };
        let e = bound.extent();
        let r1 = (config.resolution - 1) as f32;
        let voxel = [e[0] / r1, e[1] / r1, e[2] / r1];
        let trunc = config.truncation_voxels * voxel[0].max(voxel[1]).max(voxel[2]);
        Ok(Self {
            config,
            bound,
            voxel,
            trunc,
            storage,
        })
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &TsdfConfig {
        &self.config
    }

    /// The scene bound.
    #[inline]
    #[must_use]
    pub fn bound(&self) -> SceneBound {
        self.bound
    }

    /// Voxel size per axis, metres.
    #[inline]
    #[must_use]
    pub fn voxel_size(&self) -> [f32; 3] {
        self.voxel
    }

    /// Truncation distance, metres.
    #[inline]
    #[must_use]
    pub fn truncation(&self) -> f32 {
        self.trunc
    }

    /// The raw storage (for serialisation).
    #[must_use]
    pub fn data(&self) -> TsdfData<'_> {
        match &self.storage {
            Storage::F32 { sum, count } => TsdfData::F32 { sum, count },
            Storage::Fixed { sum, count, value } => TsdfData::Fixed { sum, count, value },
        }
    }

    /// The raw storage, mutable. Writing sums and averages that do not agree
    /// breaks exact re-fusion: this is for restoring what [`Self::data`] gave.
    pub fn data_mut(&mut self) -> TsdfDataMut<'_> {
        match &mut self.storage {
            Storage::F32 { sum, count } => TsdfDataMut::F32 { sum, count },
            Storage::Fixed { sum, count, value } => TsdfDataMut::Fixed { sum, count, value },
        }
    }

    /// The value lookups read at vertex `(i, j, k)` as i16 fixed point
    /// (`+-1 = +-32767`): the stored average with fixed storage, the rounded
    /// average with f32 storage; `None` outside the grid.
    #[must_use]
    pub fn vertex_fixed(&self, i: u32, j: u32, k: u32) -> Option<i16> {
        let r = self.config.resolution;
        if i >= r || j >= r || k >= r {
            return None;
        }
        let idx = self.index(i as usize, j as usize, k as usize);
        match &self.storage {
            Storage::Fixed { value, .. } => value.get(idx).copied(),
            Storage::F32 { .. } => Some(quantize(self.value_at(idx))),
        }
    }

    /// Forgets every fused frame.
    pub fn clear(&mut self) {
        match &mut self.storage {
            Storage::F32 { sum, count } => {
                sum.fill(0.0);
                count.fill(0.0);
            }
            Storage::Fixed { sum, count, value } => {
                sum.fill(0);
                count.fill(0);
                value.fill(quantize(self.config.empty_value));
            }
        }
    }

    /// Overwrites this volume with `other` (same configuration and bound):
    /// sums and counts too, so that the copy can be fused into like the original.
    pub fn copy_from(&mut self, other: &TsdfVolume<'_>) -> Result<(), TsdfError> {
        if self.config != other.config || self.bound != other.bound {
            return Err(TsdfError::BadConfig);
        }
        match (&mut self.storage, &other.storage) {
            (Storage::F32 { sum, count }, Storage::F32 { sum: s, count: c }) => {
                copy_exact(sum, s)?;
                copy_exact(count, c)?;
            }
            (
                Storage::Fixed { sum, count, value },
                Storage::Fixed {
                    sum: s,
                    count: c,
                    value: v,
                },
            ) => {
                copy_exact(sum, s)?;
                copy_exact(count, c)?;
                copy_exact(value, v)?;
            }
            _ => return Err(TsdfError::BadConfig),
        }
        Ok(())
    }

    /// Linear index of vertex `(i, j, k)`.
    #[inline(always)]
    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        let r = self.config.resolution as usize;
        i + r * (j + r * k)
    }

    /// World position of vertex `(i, j, k)`.
    #[must_use]
    pub fn vertex_position(&self, i: u32, j: u32, k: u32) -> Vec3 {
        vertex_at(self.bound.min, self.voxel, i, j, k)
    }

    /// Fused TSDF value of vertex `(i, j, k)` and its frame count (`None` outside).
    #[must_use]
    pub fn vertex(&self, i: u32, j: u32, k: u32) -> Option<(f32, u32)> {
        let r = self.config.resolution;
        if i >= r || j >= r || k >= r {
            return None;
        }
        let idx = self.index(i as usize, j as usize, k as usize);
        Some(self.value_count(idx))
    }

    /// Whether some fused frame saw world point `p`: its nearest vertex has a
    /// contribution (it lay in front of, or within the truncation behind, an
    /// observed surface). Points outside the bound are unobserved.
    #[must_use]
    pub fn observed(&self, p: Vec3) -> bool {
        let u = self.bound.normalize(p.to_array());
        let r1 = (self.config.resolution - 1) as f32;
        let mut ijk = [0u32; 3];
        for d in 0..3 {
            let x = math::floor(u[d] * r1 + 0.5);
            // Also false for NaN.
            if !(x >= 0.0 && x <= r1) {
                return false;
            }
            ijk[d] = x as u32;
        }
        self.vertex(ijk[0], ijk[1], ijk[2])
            .is_some_and(|(_, count)| count > 0)
    }

    /// TSDF value of vertex `idx` (what lookups read). Callers pass vertex
    /// indices `< resolution^3`, the storage length; `get` (as cheap as the
    /// bounds check of indexing) reads the empty value past it instead of panicking.
    #[inline(always)]
    fn value_at(&self, idx: usize) -> f32 {
        match &self.storage {
            Storage::F32 { .. } => self.value_count(idx).0,
            // The average alone: lookups touch 2 bytes per vertex.
            Storage::Fixed { value, .. } => value
                .get(idx)
                .map_or(self.config.empty_value, |&v| f32::from(v) / FIXED_ONE),
        }
    }

    #[inline(always)]
    fn value_count(&self, idx: usize) -> (f32, u32) {
        let empty = (self.config.empty_value, 0);
        match &self.storage {
            Storage::F32 { sum, count } => match (sum.get(idx), count.get(idx)) {
                (Some(&s), Some(&c)) if c > 0.0 => (s / c, c as u32),
                _ => empty,
            },
            Storage::Fixed { count, value, .. } => match (value.get(idx), count.get(idx)) {
                (Some(&v), Some(&c)) => (f32::from(v) / FIXED_ONE, u32::from(c)),
                _ => empty,
            },
        }
    }

    /// Adds a depth image seen from `pose` (camera-to-world).
    pub fn fuse(
        &mut self,
        depth: &DepthView<'_>,
        k: &Intrinsics,
        pose: &Pose,
    ) -> Result<FuseStats, TsdfError> {
        self.integrate(depth, k, pose, false)
    }

    /// Removes exactly the contribution [`Self::fuse`] added for the same image and pose.
    pub fn unfuse(
        &mut self,
        depth: &DepthView<'_>,
        k: &Intrinsics,
        pose: &Pose,
    ) -> Result<FuseStats, TsdfError> {
        self.integrate(depth, k, pose, true)
    }

    /// Re-fuses a frame fused with `old_pose` at its refined `new_pose`.
    pub fn refuse(
        &mut self,
        depth: &DepthView<'_>,
        k: &Intrinsics,
        old_pose: &Pose,
        new_pose: &Pose,
    ) -> Result<FuseStats, TsdfError> {
        self.refuse_in_parts(depth, k, old_pose, new_pose, 1, &mut run_in_turn)
    }

    /// [`Self::refuse`] with each pass split as [`Self::integrate_in_parts`] says.
    #[allow(clippy::too_many_arguments)]
    pub fn refuse_in_parts(
        &mut self,
        depth: &DepthView<'_>,
        k: &Intrinsics,
        old_pose: &Pose,
        new_pose: &Pose,
        parts: usize,
        run: &mut dyn FnMut(&mut [FusePart<'_>]),
    ) -> Result<FuseStats, TsdfError> {
        let a = self.integrate_in_parts(depth, k, old_pose, true, parts, run)?;
        let b = self.integrate_in_parts(depth, k, new_pose, false, parts, run)?;
        Ok(FuseStats {
            visited: a.visited + b.visited,
            updated: a.updated + b.updated,
            saturated: a.saturated + b.saturated,
        })
    }

    /// Vertex index box `[lo, hi)` per axis that contains the camera frustum up
    /// to `zmax`; `None` when it misses the volume.
    fn frustum_box(
        &self,
        k: &Intrinsics,
        pose: &Pose,
        zmax: f32,
    ) -> Option<([usize; 3], [usize; 3])> {
        let (w, h) = (k.width as f32, k.height as f32);
        let mut lo = pose.translation;
        let mut hi = pose.translation;
        for (u, v) in [
            (-0.5, -0.5),
            (w - 0.5, -0.5),
            (-0.5, h - 0.5),
            (w - 0.5, h - 0.5),
        ] {
            let p = pose.transform_point(k.unproject(u, v, zmax));
            lo = lo.min(p);
            hi = hi.max(p);
        }
        let r = self.config.resolution as f32;
        let mut a = [0usize; 3];
        let mut b = [0usize; 3];
        for d in 0..3 {
            let l = math::floor((lo[d] - self.bound.min[d]) / self.voxel[d]) - 1.0;
            let u = math::ceil((hi[d] - self.bound.min[d]) / self.voxel[d]) + 2.0;
            let l = l.clamp(0.0, r);
            let u = u.clamp(0.0, r);
            // clamp() keeps NaN: `l >= u` would let it through, so test `l < u`.
            if l.partial_cmp(&u) != Some(core::cmp::Ordering::Less) {
                return None;
            }
            a[d] = l as usize;
            b[d] = u as usize;
        }
        Some((a, b))
    }

    /// Adds (or with `remove`, removes) a depth image in up to `parts`
    /// (at most [`MAX_FUSE_PARTS`]) independent slabs of vertex layers, which
    /// `run` may run in any order or at once: each writes only its own
    /// vertices, so the volume and the statistics are the same bits however
    /// the parts are split or run. A part `run` leaves unrun runs on the
    /// calling thread afterwards.
    pub fn integrate_in_parts(
        &mut self,
        depth: &DepthView<'_>,
        k: &Intrinsics,
        pose: &Pose,
        remove: bool,
        parts: usize,
        run: &mut dyn FnMut(&mut [FusePart<'_>]),
    ) -> Result<FuseStats, TsdfError> {
        if depth.width() != k.width || depth.height() != k.height {
            return Err(TsdfError::ImageMismatch);
        }
        if !pose.is_finite() {
            return Err(TsdfError::BadPose);
        }
        let mut stats = FuseStats::default();
        let zmax = depth
            .data()
            .iter()
            .filter(|d| d.is_finite() && **d > 0.0)
            .fold(0.0f32, |a, &d| a.max(d));
        if zmax <= 0.0 {
            return Ok(stats);
        }
        let trunc = self.trunc;
        let Some((lo, hi)) = self.frustum_box(k, pose, zmax + trunc) else {
            return Ok(stats);
        };
        let inv = pose.inverse();
        let pass = FusePass {
            lo,
            hi,
            resolution: self.config.resolution as usize,
            origin: self.bound.min,
            voxel: self.voxel,
            inv,
            step_x: inv.rotation * Vec3::new(self.voxel[0], 0.0, 0.0),
            trunc,
            inv_trunc: 1.0 / trunc,
            empty_q: quantize(self.config.empty_value),
            reach: zmax + trunc,
            remove,
        };
        let layer = pass.resolution * pass.resolution;
        let layers = hi[2] - lo[2];
        let n = parts.clamp(1, MAX_FUSE_PARTS).min(layers.max(1));
        // The slabs' vertices, layer `lo[2]` on, cut into `n` runs of whole layers.
        let (_, mut rest) = self.storage.reborrow().split_at(lo[2] * layer);
        let mut first = lo[2];
        let mut slabs: [FusePart<'_>; MAX_FUSE_PARTS] = core::array::from_fn(|p| {
            // `n >= 1`; the checked division keeps the panic path out.
            let share = (layers * (p + 1)).checked_div(n).unwrap_or(layers);
            let end = if p < n { lo[2] + share } else { first };
            let (own, tail) = rest.take().split_at((end - first) * layer);
            rest = tail;
            let part = FusePart {
                pass,
                depth: *depth,
                k: *k,
                storage: own,
                layers: (first, end),
                stats: FuseStats::default(),
                done: false,
            };
            first = end;
            part
        });
        let slabs = slabs.get_mut(..n).unwrap_or_default();
        run(slabs);
        for part in slabs.iter_mut() {
            if !part.done {
                part.run();
            }
            stats.visited += part.stats.visited;
            stats.updated += part.stats.updated;
            stats.saturated += part.stats.saturated;
        }
        Ok(stats)
    }

    fn integrate(
        &mut self,
        depth: &DepthView<'_>,
        k: &Intrinsics,
        pose: &Pose,
        remove: bool,
    ) -> Result<FuseStats, TsdfError> {
        self.integrate_in_parts(depth, k, pose, remove, 1, &mut run_in_turn)
    }

    /// Cell of normalised coordinate `u`: base vertex, fractions, and the
    /// derivative scale per axis (`resolution - 1`, or 0 where `u` was clamped).
    #[inline(always)]
    fn cell(&self, u: [f32; 3]) -> ([usize; 3], [f32; 3], [f32; 3]) {
        let r1 = (self.config.resolution - 1) as f32;
        let mut base = [0usize; 3];
        let mut fr = [0.0f32; 3];
        let mut live = [0.0f32; 3];
        for d in 0..3 {
            let x = u[d] * r1;
            // NaN lands at 0 with a zero derivative.
            let xc = if x.is_nan() { 0.0 } else { x.clamp(0.0, r1) };
            live[d] = if x.is_nan() || x != xc { 0.0 } else { r1 };
            let b = math::floor(xc).min(r1 - 1.0);
            base[d] = b as usize;
            fr[d] = xc - b;
        }
        (base, fr, live)
    }

    /// Offsets from a cell's base vertex to the first vertex of each of its 4
    /// x-neighbour pairs (pair `p` holds corners `2p` and `2p + 1`).
    #[inline(always)]
    fn pair_offsets(&self) -> [usize; 4] {
        let r = self.config.resolution as usize;
        [0, r, r * r, r + r * r]
    }

    /// Values of the 8 vertices of the cell whose base vertex has index `i0`
    /// (corner bit 0 = x, 1 = y, 2 = z).
    #[inline(always)]
    fn cell_values(&self, i0: usize) -> [f32; 8] {
        let mut v = [0.0f32; 8];
        for (pair, off) in self.pair_offsets().into_iter().enumerate() {
            v[2 * pair] = self.value_at(i0 + off);
            v[2 * pair + 1] = self.value_at(i0 + off + 1);
        }
        v
    }

    /// [`Self::cell`] of the (up to) 8 points of `rows` from `i` on, 8 lanes at
    /// a time (bit for bit the scalar function's results), with the cells'
    /// vertices requested from memory now: the gathers of a block miss the
    /// cache, and asking a block ahead overlaps them with the previous block's
    /// arithmetic. Lanes past the end hold the cell of `u = 0`.
    #[inline(always)]
    fn cells(&self, [ux, uy, uz]: [&[f32]; 3], i: usize) -> Cells {
        let n = ux.len();
        let lanes = n.saturating_sub(i).min(8);
        let r1 = f32x8::splat((self.config.resolution - 1) as f32);
        let mut cells = Cells::EMPTY;
        let mut base = [[0i32; 8]; 3];
        for (d, row) in [ux, uy, uz].into_iter().enumerate() {
            let u = simd::load(row.get(i..i + lanes).unwrap_or_default());
            let x = u * r1;
            let nan = x.is_nan();
            // NaN lands at 0 with a zero derivative, as in `cell` (the fast
            // min and max differ from `clamp` only on NaN lanes).
            let xc = nan.select(f32x8::ZERO, x.fast_max(f32x8::ZERO).fast_min(r1));
            // Unordered: NaN lanes count as clamped too.
            let clamped = xc.simd_ne(x);
            cells.live[d] = clamped.select(f32x8::ZERO, r1);
            let b = xc.floor().min(r1 - f32x8::ONE);
            cells.frac[d] = xc - b;
            base[d] = b.trunc_int().to_array();
        }
        let offsets = self.pair_offsets();
        for (j, i0) in cells.base.iter_mut().enumerate().take(lanes) {
            // In `0..resolution - 1` on every axis: the casts are exact.
            *i0 = self.index(
                base[0][j] as usize,
                base[1][j] as usize,
                base[2][j] as usize,
            );
            // Corners x and x + 1 share a cache line nearly always.
            for off in offsets {
                match &self.storage {
                    Storage::F32 { sum, count } => {
                        simd::prefetch_at(sum, *i0 + off);
                        simd::prefetch_at(count, *i0 + off);
                    }
                    Storage::Fixed { value, .. } => simd::prefetch_at(value, *i0 + off),
                }
            }
        }
        cells
    }

    /// The 8 vertex values of each of the first `lanes` cells of `cells` (row
    /// `c`: corner bit 0 = x, 1 = y, 2 = z), as [`Self::cell_values`] reads them.
    #[inline(always)]
    fn cells_values(&self, cells: &Cells, lanes: usize) -> [f32x8; 8] {
        let mut v = [[0.0f32; 8]; 8];
        match &self.storage {
            Storage::Fixed { value, .. } => {
                let empty = self.config.empty_fixed();
                let mut q = [[empty; 8]; 8];
                for (j, &i0) in cells.base.iter().enumerate().take(lanes) {
                    // Corners x and x + 1 are neighbours in memory: one read each.
                    for (pair, off) in self.pair_offsets().into_iter().enumerate() {
                        if let Some(&[a, b]) = value.get(i0 + off..i0 + off + 2) {
                            q[2 * pair][j] = a;
                            q[2 * pair + 1][j] = b;
                        }
                    }
                }
                let one = f32x8::splat(FIXED_ONE);
                return q.map(|c| f32x8::new(c.map(f32::from)) / one);
            }
            Storage::F32 { .. } => {
                for (j, &i0) in cells.base.iter().enumerate().take(lanes) {
                    for (vc, x) in v.iter_mut().zip(self.cell_values(i0)) {
                        vc[j] = x;
                    }
                }
            }
        }
        v.map(f32x8::new)
    }

    /// Trilinear TSDF at normalised coordinate `u` (clamped to the bound) and its
    /// gradient w.r.t. `u` (zero on clamped axes).
    #[must_use]
    pub fn sample(&self, u: [f32; 3]) -> (f32, [f32; 3]) {
        let (base, fr, live) = self.cell(u);
        let (t, g) = trilinear(self.cell_values(self.index(base[0], base[1], base[2])), fr);
        (t, [g[0] * live[0], g[1] * live[1], g[2] * live[2]])
    }

    /// Batch lookup at `u` (SoA `3 * n`): writes `t` (or `tanh(t)` when
    /// `apply_tanh`) into `out` (`n`) and, if given, `d out / d u` into `grad`
    /// (SoA `3 * n`, overwritten) for the backward pass. Gathers are scalar, the
    /// interpolation and `tanh` run on 8 points at a time.
    pub fn lookup(
        &self,
        u: &[f32],
        n: usize,
        apply_tanh: bool,
        out: &mut [f32],
        grad: Option<&mut [f32]>,
    ) -> Result<(), TsdfError> {
        check_len(u, 3 * n)?;
        check_len(out, n)?;
        let short = ShapeError::Length {
            expected: 3 * n,
            got: u.len(),
        };
        let rows = soa_rows(u, n).ok_or(short)?;
        let mut grad = match grad {
            Some(g) => {
                check_len(g, 3 * n)?;
                let short = ShapeError::Length {
                    expected: 3 * n,
                    got: g.len(),
                };
                Some(soa_rows_mut(g, n).ok_or(short)?)
            }
            None => None,
        };
        let mut i = 0;
        let mut next = self.cells(rows, 0);
        while i < n {
            let lanes = (n - i).min(8);
            let cells = next;
            next = self.cells(rows, i + lanes);
            let v = self.cells_values(&cells, lanes);
            let (fr, live) = (cells.frac, cells.live);
            let (mut t, g) = trilinear(v, fr);
            let mut g = [g[0] * live[0], g[1] * live[1], g[2] * live[2]];
            if apply_tanh {
                t = t.tanh();
                let s = f32x8::ONE - t * t;
                g = [g[0] * s, g[1] * s, g[2] * s];
            }
            // `i + lanes <= n`, the length of `out` and of each gradient row.
            if let Some(o) = out.get_mut(i..i + lanes) {
                simd::store(o, t);
            }
            if let Some(gr) = grad.as_mut() {
                for (row, gd) in gr.iter_mut().zip(&g) {
                    if let Some(s) = row.get_mut(i..i + lanes) {
                        simd::store(s, *gd);
                    }
                }
            }
            i += lanes;
        }
        Ok(())
    }
}

/// The cells of 8 points: the index of each base vertex, the fractions and
/// the derivative scales per axis (see [`TsdfVolume::cell`]).
#[derive(Clone, Copy)]
struct Cells {
    base: [usize; 8],
    frac: [f32x8; 3],
    live: [f32x8; 3],
}

impl Cells {
    const EMPTY: Self = Self {
        base: [0; 8],
        frac: [f32x8::ZERO; 3],
        live: [f32x8::ZERO; 3],
    };
}

/// World position of vertex `(i, j, k)` of a grid at `origin` with `voxel` spacing.
#[inline(always)]
fn vertex_at(origin: [f32; 3], voxel: [f32; 3], i: u32, j: u32, k: u32) -> Vec3 {
    Vec3::new(
        origin[0] + i as f32 * voxel[0],
        origin[1] + j as f32 * voxel[1],
        origin[2] + k as f32 * voxel[2],
    )
}

/// Most parts one fusion pass splits into ([`TsdfVolume::integrate_in_parts`]).
pub const MAX_FUSE_PARTS: usize = 16;

/// Runs the parts of a fusion pass one after the other on the calling thread.
pub fn run_in_turn(parts: &mut [FusePart<'_>]) {
    for part in parts {
        part.run();
    }
}

/// What every part of one fusion pass shares: the frustum box, the camera and
/// the grid's geometry.
#[derive(Clone, Copy, Debug)]
struct FusePass {
    lo: [usize; 3],
    hi: [usize; 3],
    resolution: usize,
    origin: [f32; 3],
    voxel: [f32; 3],
    inv: Pose,
    step_x: Vec3,
    trunc: f32,
    inv_trunc: f32,
    empty_q: i16,
    reach: f32,
    remove: bool,
}

/// One slab of vertex layers of a fusion pass, with the volume's storage of
/// those layers borrowed mutably: parts of one pass touch disjoint memory and
/// can run on different threads ([`TsdfVolume::integrate_in_parts`]).
#[derive(Debug)]
pub struct FusePart<'a> {
    pass: FusePass,
    depth: DepthView<'a>,
    k: Intrinsics,
    storage: Storage<'a>,
    /// Vertex layers `[first, end)` along z.
    layers: (usize, usize),
    stats: FuseStats,
    done: bool,
}

impl FusePart<'_> {
    /// Fuses (or removes) the image on this part's vertices; a second call does nothing.
    pub fn run(&mut self) {
        if self.done {
            return;
        }
        self.done = true;
        let p = self.pass;
        let r = p.resolution;
        let base = self.layers.0 * r * r;
        let (wpx, hpx) = (self.k.width as f32, self.k.height as f32);
        let k = &self.k;
        let stats = &mut self.stats;
        for kz in self.layers.0..self.layers.1 {
            for jy in p.lo[1]..p.hi[1] {
                let start = p.inv.transform_point(vertex_at(
                    p.origin,
                    p.voxel,
                    p.lo[0] as u32,
                    jy as u32,
                    kz as u32,
                ));
                let Some((a, b)) = row_in_view(start, p.step_x, p.hi[0] - p.lo[0], k, p.reach)
                else {
                    continue;
                };
                // Stepped, not multiplied, to the first vertex: the same
                // rounding as a walk over the whole row.
                let mut pc = start;
                for _ in 0..a {
                    pc += p.step_x;
                }
                // This part's storage starts at layer `layers.0`.
                let row = r * (jy + r * kz) - base;
                for ix in p.lo[0] + a..p.lo[0] + b {
                    let pt = pc;
                    pc += p.step_x;
                    stats.visited += 1;
                    let Some((u, v)) = nearest_pixel(pt, k, wpx, hpx) else {
                        continue;
                    };
                    let Some(d) = self.depth.valid_at(u, v) else {
                        continue;
                    };
                    let sdf = d - pt.z;
                    if sdf < -p.trunc {
                        continue;
                    }
                    let t = (sdf * p.inv_trunc).min(1.0);
                    // Indices past this part's storage (none: the split follows
                    // the layers) read `None` and are skipped, never a panic.
                    let idx = row + ix;
                    match &mut self.storage {
                        Storage::F32 { sum, count } => {
                            let (Some(s), Some(c)) = (sum.get_mut(idx), count.get_mut(idx)) else {
                                continue;
                            };
                            if p.remove {
                                *s -= t;
                                *c -= 1.0;
                            } else {
                                *s += t;
                                *c += 1.0;
                            }
                        }
                        Storage::Fixed { sum, count, value } => {
                            let (Some(s), Some(c), Some(v)) =
                                (sum.get_mut(idx), count.get_mut(idx), value.get_mut(idx))
                            else {
                                continue;
                            };
                            let q = math::round(t * FIXED_ONE) as i32;
                            if p.remove {
                                if *c == 0 {
                                    stats.saturated += 1;
                                    continue;
                                }
                                *s -= q;
                                *c -= 1;
                            } else {
                                if *c == u16::MAX {
                                    stats.saturated += 1;
                                    continue;
                                }
                                *s += q;
                                *c += 1;
                            }
                            *v = if *c == 0 {
                                p.empty_q
                            } else {
                                average_q(*s, *c)
                            };
                        }
                    }
                    stats.updated += 1;
                }
            }
        }
    }
}

/// The pixel nearest to camera-frame point `p`'s projection; `None` behind
/// the camera or outside the `w` x `h` image.
#[inline(always)]
fn nearest_pixel(p: Vec3, k: &Intrinsics, w: f32, h: f32) -> Option<(u32, u32)> {
    if p.z <= 0.0 {
        return None;
    }
    let iz = 1.0 / p.z;
    let u = k.fx * p.x * iz + k.cx;
    let v = k.fy * p.y * iz + k.cy;
    // Centres at integers, so [-0.5, w - 0.5) maps inside.
    let (uf, vf) = (math::floor(u + 0.5), math::floor(v + 0.5));
    (uf >= 0.0 && vf >= 0.0 && uf < w && vf < h).then_some((uf as u32, vf as u32))
}

/// The part `[a, b)` of a row of `n` vertices, camera-frame positions
/// `start + t * step`, that can pass the fusion test: in front of the camera,
/// no farther than `reach`, and projecting into the image. Each condition is
/// linear in `t` (the image bounds multiplied by the depth), so the part is an
/// interval; it is widened by a margin in value and a vertex at each end, so
/// that every vertex the per-vertex test accepts lies inside (the test stays,
/// and the fused values are the same as without the clipping). `None` when no
/// vertex can pass; the whole row when a bound is not a number.
fn row_in_view(
    start: Vec3,
    step: Vec3,
    n: usize,
    k: &Intrinsics,
    reach: f32,
) -> Option<(usize, usize)> {
    let (w, h) = (k.width as f32, k.height as f32);
    // Each condition is `g . p + g0 >= 0`.
    let conditions = [
        (Vec3::Z, 0.0),
        (-Vec3::Z, reach),
        (Vec3::new(k.fx, 0.0, k.cx + 0.5), 0.0),
        (Vec3::new(-k.fx, 0.0, w - 0.5 - k.cx), 0.0),
        (Vec3::new(0.0, k.fy, k.cy + 0.5), 0.0),
        (Vec3::new(0.0, -k.fy, h - 0.5 - k.cy), 0.0),
    ];
    let last = n as f32;
    let (mut a, mut b) = (0.0f32, last);
    for (g, g0) in conditions {
        let c0 = g.dot(start) + g0;
        let cs = g.dot(step);
        let size = g.abs().dot(start.abs() + step.abs() * last) + g0.abs();
        let m = 1e-4 * size + 1e-6;
        if !(c0.is_finite() && cs.is_finite() && m.is_finite()) {
            return Some((0, n));
        }
        // Where `c0 + t * cs` crosses `-m`.
        let cross = (-m - c0) / cs;
        if cs > 0.0 {
            a = a.max(math::floor(cross) - 1.0);
        } else if cs < 0.0 {
            b = b.min(math::ceil(cross) + 2.0);
        } else if c0 < -m {
            return None;
        }
    }
    // `a` and `b` are numbers: every `cross` used is finite / nonzero.
    let a = a.clamp(0.0, last);
    let b = b.clamp(0.0, last);
    (a < b).then_some((a as usize, b as usize))
}

/// Trilinear interpolation of corner values `v` (bit 0 = x, 1 = y, 2 = z) at
/// fractions `f`, as nested lerps (exact for constant fields), with its
/// gradient w.r.t. the fractions.
#[inline(always)]
fn trilinear<T>(v: [T; 8], f: [T; 3]) -> (T, [T; 3])
where
    T: Copy + core::ops::Add<Output = T> + core::ops::Sub<Output = T> + core::ops::Mul<Output = T>,
{
    let lerp = |a: T, b: T, t: T| a + t * (b - a);
    let cx = [
        [lerp(v[0], v[1], f[0]), lerp(v[4], v[5], f[0])],
        [lerp(v[2], v[3], f[0]), lerp(v[6], v[7], f[0])],
    ];
    let dx = [[v[1] - v[0], v[5] - v[4]], [v[3] - v[2], v[7] - v[6]]];
    let cxy = [
        lerp(cx[0][0], cx[1][0], f[1]),
        lerp(cx[0][1], cx[1][1], f[1]),
    ];
    let dyy = [cx[1][0] - cx[0][0], cx[1][1] - cx[0][1]];
    let dxy = [
        lerp(dx[0][0], dx[1][0], f[1]),
        lerp(dx[0][1], dx[1][1], f[1]),
    ];
    let t = lerp(cxy[0], cxy[1], f[2]);
    (
        t,
        [
            lerp(dxy[0], dxy[1], f[2]),
            lerp(dyy[0], dyy[1], f[2]),
            cxy[1] - cxy[0],
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Quat;

    #[test]
    fn empty_volume_samples_empty_value_and_rejects_bad_input() {
        let cfg = TsdfConfig {
            resolution: 8,
            ..TsdfConfig::default()
        };
        let plan = TsdfVolume::plan(&cfg);
        let mut buf = [0u8; 8192];
        assert!(plan.bytes() <= buf.len());
        let mut arena = Arena::new(&mut buf);
        let vol = TsdfVolume::new(cfg, SceneBound::new([0.0; 3], [1.0; 3]), &mut arena).unwrap();
        let (t, g) = vol.sample([0.3, 0.5, 0.9]);
        assert_eq!((t, g), (1.0, [0.0; 3]));
        let (t, _) = vol.sample([f32::NAN, -5.0, 7.0]);
        assert_eq!(t, 1.0);
        let mut out = [0.0f32; 2];
        assert!(vol.lookup(&[0.0; 5], 2, true, &mut out, None).is_err());
        let bad = TsdfConfig {
            resolution: 1,
            ..cfg
        };
        assert!(bad.validate().is_err());
    }

    /// Fusion with clipped rows gives, bit for bit, the sums and counts of a
    /// walk over every vertex of the frustum box with the per-vertex test.
    #[test]
    fn clipped_fusion_equals_a_walk_over_the_whole_box() {
        const R: usize = 32;
        const N: usize = R * R * R;
        const W: usize = 64;
        const H: usize = 48;
        let cfg = TsdfConfig {
            resolution: R as u32,
            truncation_voxels: 3.0,
            storage: TsdfStorage::F32,
            empty_value: 1.0,
        };
        let mut buf = [0u8; 2 * 4 * N + 256];
        assert!(TsdfVolume::plan(&cfg).bytes() <= buf.len());
        let mut arena = Arena::new(&mut buf);
        let mut vol =
            TsdfVolume::new(cfg, SceneBound::new([-1.0; 3], [1.0; 3]), &mut arena).unwrap();
        let k = Intrinsics::new(50.0, 52.0, 31.5, 23.5, W as u32, H as u32).unwrap();
        let mut rng = crate::rng::SplitMix64::new(11);
        let mut depth = [0f32; W * H];
        let (mut ref_sum, mut ref_count) = ([0f32; N], [0f32; N]);
        let mut fused = 0u64;
        for _ in 0..24 {
            for d in depth.iter_mut() {
                *d = if rng.below(8) == 0 {
                    0.0
                } else {
                    rng.uniform(0.2, 2.5)
                };
            }
            let q = Quat::from_euler(
                glam::EulerRot::YXZ,
                rng.uniform(-3.1, 3.1),
                rng.uniform(-1.5, 1.5),
                rng.uniform(-3.1, 3.1),
            );
            let t = Vec3::new(
                rng.uniform(-1.5, 1.5),
                rng.uniform(-1.5, 1.5),
                rng.uniform(-1.5, 1.5),
            );
            let pose = Pose::from_quat_translation(q, t);
            let view = DepthView::new(W as u32, H as u32, &depth).unwrap();
            fused += vol.fuse(&view, &k, &pose).unwrap().updated;
            let zmax = depth.iter().fold(0.0f32, |a, &d| a.max(d));
            let trunc = vol.truncation();
            let Some((lo, hi)) = vol.frustum_box(&k, &pose, zmax + trunc) else {
                continue;
            };
            let inv = pose.inverse();
            let step = inv.rotation * Vec3::new(vol.voxel[0], 0.0, 0.0);
            for kz in lo[2]..hi[2] {
                for jy in lo[1]..hi[1] {
                    let mut p = inv.transform_point(vol.vertex_position(
                        lo[0] as u32,
                        jy as u32,
                        kz as u32,
                    ));
                    for ix in lo[0]..hi[0] {
                        let here = p;
                        p += step;
                        let Some((u, v)) = nearest_pixel(here, &k, W as f32, H as f32) else {
                            continue;
                        };
                        let Some(d) = view.valid_at(u, v) else {
                            continue;
                        };
                        let sdf = d - here.z;
                        if sdf >= -trunc {
                            let i = vol.index(ix, jy, kz);
                            ref_sum[i] += (sdf * (1.0 / trunc)).min(1.0);
                            ref_count[i] += 1.0;
                        }
                    }
                }
            }
        }
        assert!(fused > 20_000, "{fused}");
        let Storage::F32 { sum, count } = &vol.storage else {
            panic!("f32 storage");
        };
        for i in 0..N {
            assert_eq!(sum[i].to_bits(), ref_sum[i].to_bits(), "sum {i}");
            assert_eq!(count[i].to_bits(), ref_count[i].to_bits(), "count {i}");
        }
    }

    /// Every vertex of a row that the per-vertex test accepts (stepping as
    /// `integrate` steps) lies in the clipped part, and the clipping skips
    /// most of the rows' vertices that no test accepts.
    #[test]
    fn row_clipping_keeps_every_vertex_the_test_accepts() {
        let k = Intrinsics::new(525.0, 530.0, 319.5, 239.5, 640, 480).unwrap();
        let (w, h) = (k.width as f32, k.height as f32);
        let mut rng = crate::rng::SplitMix64::new(7);
        let (mut accepted, mut rejected, mut rejected_skipped) = (0usize, 0usize, 0usize);
        for _ in 0..4000 {
            let start = Vec3::new(
                rng.uniform(-4.0, 4.0),
                rng.uniform(-4.0, 4.0),
                rng.uniform(-2.0, 5.0),
            );
            let dir = Vec3::new(
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
            );
            // Some rows nearly parallel to the image plane or an image edge.
            let dir = if rng.coin() {
                Vec3::new(dir.x, dir.y * 1e-6, dir.z * 1e-6)
            } else {
                dir
            };
            let step = dir.normalize_or_zero() * rng.uniform(0.005, 0.05);
            let n = 1 + rng.below(300) as usize;
            let reach = rng.uniform(0.5, 6.0);
            let part = row_in_view(start, step, n, &k, reach);
            let mut p = start;
            for t in 0..n {
                let pass = nearest_pixel(p, &k, w, h).is_some() && p.z <= reach;
                let inside = part.is_some_and(|(a, b)| a <= t && t < b);
                if pass {
                    accepted += 1;
                    assert!(
                        inside,
                        "row {start} + t {step}, n {n}: t {t} cut, part {part:?}"
                    );
                } else {
                    rejected += 1;
                    rejected_skipped += usize::from(!inside);
                }
                p += step;
            }
        }
        assert!(accepted > 10_000, "{accepted}");
        assert!(
            rejected_skipped * 10 > rejected * 9,
            "skipped {rejected_skipped} of {rejected}"
        );
    }
}
