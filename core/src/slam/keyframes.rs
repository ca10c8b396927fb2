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
pub struct KeyframeStoreConfig {
    /// Rays the store holds.
    pub max_rays: usize,
    /// Keyframe slots.
    pub max_keyframes: usize,
    /// Share of a keyframe's pixels stored (0.05).
    pub pixel_fraction: f32,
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
        (id < self.keyframes).then(|| row_to_pose(&self.poses[id]))
    }

    /// Sets the pose of keyframe slot `id` (bundle adjustment).
    pub fn set_pose(&mut self, id: usize, pose: &Pose) {
        if id < self.keyframes && pose.is_finite() {
            self.poses[id] = pose_to_row(pose);
        }
    }

    /// Frame index of keyframe slot `id`.
    #[must_use]
    pub fn frame_index(&self, id: usize) -> Option<u32> {
        (id < self.keyframes).then(|| self.frame_ids[id])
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
        if !pose.is_finite() || k.width != frame.depth.width() || k.height != frame.depth.height() {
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
        self.poses[slot] = pose_to_row(pose);
        self.frame_ids[slot] = frame_index;
        self.added_order[slot] = self.next_order;
        self.next_order = self.next_order.wrapping_add(1);
        let (w, h) = (frame.depth.width(), frame.depth.height());
        let count = ((w as f32 * h as f32 * self.config.pixel_fraction) as usize).max(1);
        let data = frame.rgb.data();
        for _ in 0..count {
            let (u, v) = (rng.below(w), rng.below(h));
            let i = 3 * (v as usize * w as usize + u as usize);
            let ray = KeyframeRay {
                u: u as u16,
                v: v as u16,
                rgb: [data[i], data[i + 1], data[i + 2], 0],
                depth: frame.depth.valid_at(u, v).unwrap_or(0.0),
                keyframe: slot as u32,
            };
            self.offer(ray, rng);
        }
        Ok(slot)
    }

    fn offer(&mut self, ray: KeyframeRay, rng: &mut SplitMix64) {
        self.offered += 1;
        if self.len < self.rays.len() {
            self.rays[self.len] = ray;
            self.len += 1;
        } else {
            let j = rng.next_u64() % self.offered;
            if (j as usize) < self.rays.len() {
                self.rays[j as usize] = ray;
            }
        }
    }

    /// Frees the oldest slot but slot 0 and drops its rays; returns the slot.
    fn retire_oldest(&mut self) -> usize {
        let mut oldest = 1;
        for id in 1..self.keyframes {
            if self.added_order[id].wrapping_sub(self.added_order[oldest]) > u32::MAX / 2 {
                oldest = id;
            }
        }
        let mut i = 0;
        while i < self.len {
            if self.rays[i].keyframe as usize == oldest {
                self.len -= 1;
                self.rays[i] = self.rays[self.len];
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
            let s = self.rays[rng.below(self.len as u32) as usize];
            let pose = row_to_pose(&self.poses[s.keyframe as usize]);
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
