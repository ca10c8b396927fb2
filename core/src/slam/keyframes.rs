//! The keyframe ray store (Co-SLAM / QQ-SLAM): instead of whole keyframe images,
//! a random 5% of each keyframe's pixels (pixel, colour, depth) in one
//! fixed-capacity array, plus the keyframe poses.
//!
//! **When the ray array is full** new rays enter by reservoir sampling: the
//! `s`-th ray ever offered replaces a uniformly random stored ray with
//! probability `capacity / s`, so the store stays a uniform sample of every
//! keyframe's rays (old keyframes keep proportionally fewer, never none at once).
//! **When the keyframe slots are full**, the oldest keyframe but the first (whose
//! pose anchors the map) is retired: its rays are dropped and its slot reused.

use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::glam::{Mat3, Vec3};
use crate::rng::SplitMix64;
use crate::scene::{Ray, SceneError};

/// One stored ray: its pixel in the keyframe, colour and depth.
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct KeyframeRay {
    /// Pixel column.
    pub u: u16,
    /// Pixel row.
    pub v: u16,
    /// Colour (RGB, 4th byte unused).
    pub rgb: [u8; 4],
    /// Depth in metres (0: invalid).
    pub depth: f32,
    /// Keyframe slot.
    pub keyframe: u32,
}

/// Capacities and the sampling share.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct KeyframeStoreConfig {
    /// Rays the store holds.
    pub max_rays: usize,
    /// Keyframe slots.
    pub max_keyframes: usize,
    /// Share of a keyframe's pixels stored (0.05).
    pub pixel_fraction: f32,
}

impl KeyframeStoreConfig {
    /// A desktop's store: Co-SLAM keeps every keyframe's rays, and 4 M rays
    /// hold about 500 keyframes of 640x480 at 5% each.
    pub const DESKTOP: Self = Self {
        max_rays: 4_000_000,
        max_keyframes: 512,
        pixel_fraction: 0.05,
    };
}

impl Default for KeyframeStoreConfig {
    fn default() -> Self {
        Self {
            max_rays: 1 << 20,
            max_keyframes: 256,
            pixel_fraction: 0.05,
        }
    }
}

/// Keyframe rays and poses in arena memory.
#[derive(Debug)]
pub struct KeyframeStore<'a> {
    config: KeyframeStoreConfig,
    rays: &'a mut [KeyframeRay],
    len: usize,
    offered: u64,
    poses: &'a mut [[f32; 12]],
    frame_ids: &'a mut [u32],
    added_order: &'a mut [u32],
    keyframes: usize,
    next_order: u32,
    intrinsics: Option<Intrinsics>,
}

fn pose_to_row(p: &Pose) -> [f32; 12] {
    let r = p.rotation;
    [
        r.x_axis.x,
        r.y_axis.x,
        r.z_axis.x,
        p.translation.x,
        r.x_axis.y,
        r.y_axis.y,
        r.z_axis.y,
        p.translation.y,
        r.x_axis.z,
        r.y_axis.z,
        r.z_axis.z,
        p.translation.z,
    ]
}

fn row_to_pose(m: &[f32; 12]) -> Pose {
    Pose {
        rotation: Mat3::from_cols(
            Vec3::new(m[0], m[4], m[8]),
            Vec3::new(m[1], m[5], m[9]),
            Vec3::new(m[2], m[6], m[10]),
        ),
        translation: Vec3::new(m[3], m[7], m[11]),
    }
}

impl<'a> KeyframeStore<'a> {
    /// Arena memory.
    #[must_use]
    pub fn plan(config: &KeyframeStoreConfig) -> ArenaPlan {
        ArenaPlan::new()
            .with::<KeyframeRay>(config.max_rays)
            .with::<[f32; 12]>(config.max_keyframes)
            .with::<u32>(config.max_keyframes)
            .with::<u32>(config.max_keyframes)
    }

    /// An empty store.
    pub fn new(config: KeyframeStoreConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        if config.max_rays == 0
            || config.max_keyframes < 2
            || !(config.pixel_fraction > 0.0 && config.pixel_fraction <= 1.0)
        {
            return Err(SceneError::BadConfig);
        }
        Ok(Self {
            config,
            rays: arena.alloc(config.max_rays)?,
            len: 0,
            offered: 0,
            poses: arena.alloc(config.max_keyframes)?,
            frame_ids: arena.alloc(config.max_keyframes)?,
            added_order: arena.alloc(config.max_keyframes)?,
            keyframes: 0,
            next_order: 0,
            intrinsics: None,
        })
    }

    /// Stored rays.
    #[must_use]
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no ray is stored.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Keyframe slots in use.
    #[must_use]
    pub fn keyframes(&self) -> usize {
        self.keyframes
    }

    /// Pose of keyframe slot `id`.
    #[must_use]
    pub fn pose(&self, id: usize) -> Option<Pose> {
        self.poses
            .get(id)
            .filter(|_| id < self.keyframes)
            .map(row_to_pose)
    }

    /// Sets the pose of keyframe slot `id` (bundle adjustment).
    pub fn set_pose(&mut self, id: usize, pose: &Pose) {
        if let Some(row) = self.poses.get_mut(id).filter(|_| id < self.keyframes) {
            if pose.is_finite() {
                *row = pose_to_row(pose);
            }
        }
    }

    /// Frame index of keyframe slot `id`.
    #[must_use]
    pub fn frame_index(&self, id: usize) -> Option<u32> {
        self.frame_ids
            .get(id)
            .copied()
            .filter(|_| id < self.keyframes)
    }

    /// Adds a keyframe: stores its pose and `pixel_fraction` of its pixels.
    /// Returns its slot.
    pub fn add(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        pose: &Pose,
        frame_index: u32,
        rng: &mut SplitMix64,
    ) -> Result<usize, SceneError> {
        // `FrameView`'s fields are public: the colour image is checked too.
        let (w, h) = (frame.depth.width(), frame.depth.height());
        if !pose.is_finite()
            || (k.width, k.height) != (w, h)
            || (frame.rgb.width(), frame.rgb.height()) != (w, h)
        {
            return Err(SceneError::BadConfig);
        }
        if self.intrinsics.is_some_and(|i| i != *k) {
            return Err(SceneError::BadConfig);
        }
        self.intrinsics = Some(*k);
        let slot = if self.keyframes < self.config.max_keyframes {
            self.keyframes += 1;
            self.keyframes - 1
        } else {
            self.retire_oldest()
        };
        // `slot < max_keyframes`, the length of all three arrays (`new`).
        let (Some(p), Some(f), Some(o)) = (
            self.poses.get_mut(slot),
            self.frame_ids.get_mut(slot),
            self.added_order.get_mut(slot),
        ) else {
            return Err(SceneError::BadConfig);
        };
        *p = pose_to_row(pose);
        *f = frame_index;
        *o = self.next_order;
        self.next_order = self.next_order.wrapping_add(1);
        let count = ((w as f32 * h as f32 * self.config.pixel_fraction) as usize).max(1);
        for _ in 0..count {
            let (u, v) = (rng.below(w), rng.below(h));
            let [r, g, b] = frame.rgb.pixel(u, v).unwrap_or([0; 3]);
            let ray = KeyframeRay {
                u: u as u16,
                v: v as u16,
                rgb: [r, g, b, 0],
                depth: frame.depth.valid_at(u, v).unwrap_or(0.0),
                keyframe: slot as u32,
            };
            self.offer(ray, rng);
        }
        Ok(slot)
    }

    fn offer(&mut self, ray: KeyframeRay, rng: &mut SplitMix64) {
        self.offered = self.offered.saturating_add(1);
        if let Some(slot) = self.rays.get_mut(self.len) {
            *slot = ray;
            self.len += 1;
        } else {
            // `offered >= 1` here: checked_rem only avoids a divide-by-zero path.
            let j = rng.next_u64().checked_rem(self.offered).unwrap_or(0);
            if let Some(slot) = usize::try_from(j).ok().and_then(|j| self.rays.get_mut(j)) {
                *slot = ray;
            }
        }
    }

    /// Frees the oldest slot but slot 0 and drops its rays; returns the slot.
    fn retire_oldest(&mut self) -> usize {
        let mut oldest = 1;
        let mut oldest_order = self.added_order.get(1).copied().unwrap_or(0);
        let used = self.added_order.iter().take(self.keyframes);
        for (id, &order) in used.enumerate().skip(1) {
            if order.wrapping_sub(oldest_order) > u32::MAX / 2 {
                oldest = id;
                oldest_order = order;
            }
        }
        // Swap-remove its rays (`len <= rays.len()`; `get` keeps it panic-free).
        let mut i = 0;
        while i < self.len {
            let Some(ray) = self.rays.get(i) else { break };
            if ray.keyframe as usize == oldest {
                self.len -= 1;
                if let Some(&last) = self.rays.get(self.len) {
                    if let Some(r) = self.rays.get_mut(i) {
                        *r = last;
                    }
                }
            } else {
                i += 1;
            }
        }
        // Rays of the retired keyframe no longer count as offered.
        self.offered = self.offered.min(self.len as u64);
        oldest
    }

    /// Fills `out` with uniformly random stored rays, in world coordinates from
    /// their keyframes' current poses, and `groups` with their keyframe slots.
    /// Returns how many were written (0 when the store is empty).
    pub fn sample(&self, rng: &mut SplitMix64, out: &mut [Ray], groups: &mut [u16]) -> usize {
        let Some(k) = self.intrinsics else { return 0 };
        if self.len == 0 {
            return 0;
        }
        let n = out.len().min(groups.len());
        for (ray, group) in out.iter_mut().zip(groups.iter_mut()).take(n) {
            // `below(len) < len <= rays.len()` and a ray's keyframe is a slot
            // `< max_keyframes`: the fallbacks never apply.
            let i = rng.below(self.len as u32) as usize;
            let s = self.rays.get(i).copied().unwrap_or_default();
            let pose = self
                .poses
                .get(s.keyframe as usize)
                .map_or(Pose::IDENTITY, row_to_pose);
            let dir = pose.transform_vector(k.ray_direction(f32::from(s.u), f32::from(s.v)));
            let c = 1.0 / 255.0;
            *ray = Ray {
                origin: pose.translation.into(),
                dir: dir.into(),
                rgb: [
                    f32::from(s.rgb[0]) * c,
                    f32::from(s.rgb[1]) * c,
                    f32::from(s.rgb[2]) * c,
                ],
                depth: s.depth,
            };
            *group = s.keyframe as u16;
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{DepthView, RgbView};

    fn store(buf: &mut [u8], config: KeyframeStoreConfig) -> KeyframeStore<'_> {
        assert!(KeyframeStore::plan(&config).bytes() <= buf.len());
        let mut arena = Arena::new(buf);
        KeyframeStore::new(config, &mut arena).unwrap()
    }

    #[test]
    fn colour_image_of_another_size_is_an_error() {
        let mut buf = [0u8; 1 << 14];
        let config = KeyframeStoreConfig {
            max_rays: 64,
            max_keyframes: 4,
            pixel_fraction: 1.0,
        };
        let mut s = store(&mut buf, config);
        let k = Intrinsics::new(10.0, 10.0, 4.0, 4.0, 8, 8).unwrap();
        let depth = [1.0f32; 64];
        let rgb = [7u8; 3 * 4];
        // Built by hand: `FrameView::new` would refuse the pair.
        let frame = FrameView {
            rgb: RgbView::new(2, 2, &rgb).unwrap(),
            depth: DepthView::new(8, 8, &depth).unwrap(),
        };
        let mut rng = SplitMix64::new(1);
        assert_eq!(
            s.add(&frame, &k, &Pose::IDENTITY, 0, &mut rng),
            Err(SceneError::BadConfig)
        );
        assert_eq!((s.len(), s.keyframes()), (0, 0));
    }

    #[test]
    fn full_store_with_non_finite_depth_and_poses_stays_in_bounds() {
        let mut buf = [0u8; 1 << 14];
        let config = KeyframeStoreConfig {
            max_rays: 5,
            max_keyframes: 2,
            pixel_fraction: 1.0,
        };
        let mut s = store(&mut buf, config);
        let k = Intrinsics::new(1.0, 1.0, 0.0, 0.0, 3, 1).unwrap();
        let depth = [f32::NAN, f32::INFINITY, -1.0];
        let rgb = [255u8; 9];
        let frame = FrameView::new(
            RgbView::new(3, 1, &rgb).unwrap(),
            DepthView::new(3, 1, &depth).unwrap(),
        )
        .unwrap();
        let mut rng = SplitMix64::new(2);
        let mut bad = Pose::IDENTITY;
        bad.translation.x = f32::NAN;
        assert!(s.add(&frame, &k, &bad, 0, &mut rng).is_err());
        for i in 0..20 {
            let slot = s.add(&frame, &k, &Pose::IDENTITY, i, &mut rng).unwrap();
            assert!(slot < 2);
            assert!(s.len() <= 5 && s.keyframes() <= 2);
        }
        s.set_pose(7, &Pose::IDENTITY);
        assert_eq!(s.pose(7), None);
        let mut out = [Ray::default(); 8];
        let mut groups = [0u16; 8];
        assert_eq!(s.sample(&mut rng, &mut out, &mut groups), 8);
        assert!(out.iter().all(|r| r.depth == 0.0 && r.rgb == [1.0; 3]));
        assert!(groups.iter().all(|&g| g < 2));
    }
}
