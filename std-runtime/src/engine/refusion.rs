//! The TSDF prior follows bundle adjustment: the runtime keeps the depth images
//! of recent keyframes (the core keeps only a sample of each keyframe's rays)
//! and, after every keyframe's adjustment, moves the contribution of each kept
//! keyframe that the adjustment moved from the pose it was fused at to its
//! refined one (de-fusion there, fusion here, `TsdfVolume::refuse`), as the
//! paper redoes its fusion with refined poses.

use crate::config::TsdfConfig;
use crate::report::summary::RefusionStats;
use anyhow::{anyhow, Result};
use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::slam::KeyframeStore;
use qqslam_core::tsdf::{FusePart, TsdfVolume};
use std::collections::VecDeque;
use std::time::Instant;

/// Kept keyframes and their fused poses.
#[derive(Debug)]
pub struct Refusion {
    capacity: usize,
    per_keyframe: usize,
    translation: f32,
    rotation: f32,
    kept: VecDeque<Kept>,
    stats: RefusionStats,
}

#[derive(Debug)]
struct Kept {
    slot: usize,
    frame_index: u32,
    depth: Vec<f32>,
    fused_at: Pose,
}

impl Refusion {
    /// `None` when the configuration keeps no keyframes (or fuses none).
    #[must_use]
    pub fn new(tsdf: &TsdfConfig) -> Option<Self> {
        let on = tsdf.enabled && tsdf.refuse_with_refined_poses && tsdf.refuse_moved_keyframes > 0;
        on.then(|| Self {
            capacity: tsdf.refuse_moved_keyframes as usize,
            per_keyframe: tsdf.refuse_per_keyframe.max(1) as usize,
            translation: tsdf.refuse_translation,
            rotation: tsdf.refuse_rotation_degrees.to_radians(),
            kept: VecDeque::new(),
            stats: RefusionStats::default(),
        })
    }

    /// The figures so far.
    #[must_use]
    pub fn stats(&self) -> RefusionStats {
        self.stats
    }

    /// After a keyframe's own adjustment: keeps its depth at the pose it is now
    /// fused at, forgets keyframes whose slot went to a later frame, and re-fuses
    /// the kept keyframes the adjustment moved, within the budget.
    /// `slots[s]` is the store's frame index and pose in slot `s`
    /// ([`store_slots`]). Each re-fusion pass is split into `parts` slabs
    /// that `run` runs (see `TsdfVolume::integrate_in_parts`).
    #[allow(clippy::too_many_arguments)]
    pub fn after_keyframe(
        &mut self,
        slot: usize,
        depth: &[f32],
        slots: &[(u32, Pose)],
        tsdf: &mut TsdfVolume<'_>,
        k: &Intrinsics,
        parts: usize,
        run: &mut dyn FnMut(&mut [FusePart<'_>]),
    ) -> Result<()> {
        let keyframe = |s: usize| slots.get(s).copied();
        let Some((frame_index, fused_at)) = keyframe(slot) else {
            return Err(anyhow!("keyframe slot {slot} is empty after its insertion"));
        };
        // Its slot held an older keyframe whose rays are gone: that one stays
        // fused where it is, as its pose no longer changes.
        self.kept.retain(|kf| {
            kf.slot != slot && keyframe(kf.slot).map(|(i, _)| i) == Some(kf.frame_index)
        });
        if self.kept.len() == self.capacity {
            self.kept.pop_front();
        }
        self.kept.push_back(Kept {
            slot,
            frame_index,
            depth: depth.to_vec(),
            fused_at,
        });
        self.stats.kept_max = self.stats.kept_max.max(self.kept.len());

        let t = Instant::now();
        let mut moved: Vec<(f32, usize, Pose)> = Vec::new();
        for (i, kf) in self.kept.iter().enumerate() {
            let Some((_, now)) = keyframe(kf.slot) else {
                continue;
            };
            let shift = (now.translation - kf.fused_at.translation).length();
            let turn = kf.fused_at.rotation_angle_to(&now);
            if shift > self.translation || turn > self.rotation {
                // How far past its thresholds, in the larger of the two units.
                let score = (shift / self.translation.max(f32::MIN_POSITIVE))
                    .max(turn / self.rotation.max(f32::MIN_POSITIVE));
                moved.push((score, i, now));
            }
        }
        moved.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        self.stats.deferred += moved.len().saturating_sub(self.per_keyframe);
        for &(_, i, now) in moved.iter().take(self.per_keyframe) {
            let kf = &mut self.kept[i];
            let view = DepthView::new(k.width, k.height, &kf.depth)
                .map_err(|e| anyhow!("keyframe {}: depth image: {e:?}", kf.frame_index))?;
            tsdf.refuse_in_parts(&view, k, &kf.fused_at, &now, parts, run)
                .map_err(|e| anyhow!("re-fusing keyframe {}: {e:?}", kf.frame_index))?;
            kf.fused_at = now;
            self.stats.refusions += 1;
        }
        self.stats.seconds += t.elapsed().as_secs_f64();
        Ok(())
    }
}

/// The store's frame index and pose in every slot in use, for
/// [`Refusion::after_keyframe`].
#[must_use]
pub fn store_slots(store: &KeyframeStore<'_>) -> Vec<(u32, Pose)> {
    (0..store.keyframes())
        .filter_map(|s| store.frame_index(s).zip(store.pose(s)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use qqslam_core::encoding::SceneBound;
    use qqslam_core::tsdf::{run_in_turn, TsdfConfig as VolumeConfig, TsdfStorage};
    use qqslam_core::Arena;

    const W: u32 = 16;
    const H: u32 = 12;

    fn intrinsics() -> Intrinsics {
        Intrinsics::new(12.0, 12.0, 7.5, 5.5, W, H).unwrap()
    }

    /// A wavy wall about 1 m in front of the camera, different per keyframe.
    fn depth(seed: usize) -> Vec<f32> {
        (0..(W * H) as usize)
            .map(|i| 1.0 + 0.02 * ((i + 7 * seed) as f32 * 0.37).sin())
            .collect()
    }

    fn pose(x: f32, yaw: f32) -> Pose {
        let mut p = Pose::exp([0.0, 0.0, 0.0, 0.0, yaw, 0.0]);
        p.translation.x = x;
        p
    }

    /// Every vertex's (value, count), exactly as stored.
    fn vertices(v: &TsdfVolume<'_>) -> Vec<Option<(f32, u32)>> {
        let r = v.config().resolution;
        let mut out = Vec::new();
        for i in 0..r {
            for j in 0..r {
                for k in 0..r {
                    out.push(v.vertex(i, j, k));
                }
            }
        }
        out
    }

    fn settings(per_keyframe: u32) -> TsdfConfig {
        TsdfConfig {
            refuse_moved_keyframes: 8,
            refuse_per_keyframe: per_keyframe,
            ..TsdfConfig::default()
        }
    }

    /// A volume of fixed storage (exact re-fusion) over the camera's view.
    fn with_volume<R>(f: impl FnOnce(&mut TsdfVolume<'_>) -> R) -> R {
        let config = VolumeConfig {
            resolution: 24,
            truncation_voxels: 3.0,
            storage: TsdfStorage::Fixed,
            empty_value: 1.0,
        };
        let bound = SceneBound::new([-1.0, -1.0, 0.2], [1.0, 1.0, 1.6]);
        let mut memory = crate::engine::memory::arena_buffer(TsdfVolume::plan(&config).bytes());
        let mut arena = Arena::new(&mut memory);
        let mut v = TsdfVolume::new(config, bound, &mut arena).unwrap();
        f(&mut v)
    }

    fn fuse(v: &mut TsdfVolume<'_>, d: &[f32], p: &Pose) {
        let k = intrinsics();
        v.fuse(&DepthView::new(W, H, d).unwrap(), &k, p).unwrap();
    }

    /// After keyframes move, the volume is the one fused from scratch at the
    /// moved poses; a move under the thresholds leaves a keyframe where it is.
    #[test]
    fn moved_keyframes_end_where_a_fresh_fusion_at_their_poses_puts_them() {
        let k = intrinsics();
        let (d0, d1, d2) = (depth(0), depth(1), depth(2));
        let (p0, p1, p2) = (pose(0.0, 0.0), pose(0.05, 0.02), pose(0.1, 0.04));
        // Bundle adjustment moved keyframe 0 by 2 cm and 1 by 1 mm (under 5 mm).
        let (p0_moved, p1_nudged) = (pose(0.02, 0.0), pose(0.051, 0.02));
        let refused = with_volume(|v| {
            let mut r = Refusion::new(&settings(4)).unwrap();
            fuse(v, &d0, &p0);
            r.after_keyframe(0, &d0, &[(0, p0)], v, &k, 1, &mut run_in_turn)
                .unwrap();
            fuse(v, &d1, &p1);
            r.after_keyframe(1, &d1, &[(0, p0), (5, p1)], v, &k, 1, &mut run_in_turn)
                .unwrap();
            assert_eq!(r.stats().refusions, 0, "nothing moved yet");
            fuse(v, &d2, &p2);
            let slots = [(0, p0_moved), (5, p1_nudged), (10, p2)];
            r.after_keyframe(2, &d2, &slots, v, &k, 1, &mut run_in_turn)
                .unwrap();
            assert_eq!(r.stats().refusions, 1, "{:?}", r.stats());
            assert_eq!(r.stats().kept_max, 3);
            vertices(v)
        });
        let fresh = with_volume(|v| {
            fuse(v, &d0, &p0_moved);
            fuse(v, &d1, &p1);
            fuse(v, &d2, &p2);
            vertices(v)
        });
        let as_tracked = with_volume(|v| {
            fuse(v, &d0, &p0);
            fuse(v, &d1, &p1);
            fuse(v, &d2, &p2);
            vertices(v)
        });
        assert_ne!(as_tracked, fresh, "the move must change the volume");
        assert!(
            refused == fresh,
            "re-fused volume differs from the fresh fusion"
        );
    }

    /// With a budget of one, the keyframe that moved most goes first and the
    /// other waits for the next keyframe.
    #[test]
    fn the_budget_takes_the_largest_move_first_and_defers_the_rest() {
        let k = intrinsics();
        let (d0, d1, d2) = (depth(0), depth(1), depth(2));
        let (p0, p1, p2) = (pose(0.0, 0.0), pose(0.05, 0.0), pose(0.1, 0.0));
        let (p0_moved, p1_moved) = (pose(0.01, 0.0), pose(0.08, 0.0));
        let (after_one, after_two) = with_volume(|v| {
            let mut r = Refusion::new(&settings(1)).unwrap();
            fuse(v, &d0, &p0);
            r.after_keyframe(0, &d0, &[(0, p0)], v, &k, 1, &mut run_in_turn)
                .unwrap();
            fuse(v, &d1, &p1);
            r.after_keyframe(1, &d1, &[(0, p0), (5, p1)], v, &k, 1, &mut run_in_turn)
                .unwrap();
            fuse(v, &d2, &p2);
            let slots = [(0, p0_moved), (5, p1_moved), (10, p2)];
            r.after_keyframe(2, &d2, &slots, v, &k, 1, &mut run_in_turn)
                .unwrap();
            assert_eq!((r.stats().refusions, r.stats().deferred), (1, 1));
            let after_one = vertices(v);
            // The next keyframe's turn re-fuses the deferred one.
            fuse(v, &d2, &p2);
            let slots = [(0, p0_moved), (5, p1_moved), (10, p2), (15, p2)];
            r.after_keyframe(3, &d2, &slots, v, &k, 1, &mut run_in_turn)
                .unwrap();
            assert_eq!((r.stats().refusions, r.stats().deferred), (2, 1));
            (after_one, vertices(v))
        });
        let expected_one = with_volume(|v| {
            fuse(v, &d0, &p0);
            fuse(v, &d1, &p1_moved);
            fuse(v, &d2, &p2);
            vertices(v)
        });
        assert!(
            after_one == expected_one,
            "the 3 cm move was not the one re-fused"
        );
        let expected_two = with_volume(|v| {
            fuse(v, &d0, &p0_moved);
            fuse(v, &d1, &p1_moved);
            fuse(v, &d2, &p2);
            fuse(v, &d2, &p2);
            vertices(v)
        });
        assert!(after_two == expected_two);
    }

    /// A slot given to a later frame drops the keyframe that held it: its
    /// depth is not moved to the newcomer's pose.
    #[test]
    fn a_reused_slot_forgets_its_old_keyframe() {
        let k = intrinsics();
        let (d0, d1) = (depth(0), depth(1));
        let (p0, p1) = (pose(0.0, 0.0), pose(0.3, 0.1));
        with_volume(|v| {
            let mut r = Refusion::new(&settings(4)).unwrap();
            fuse(v, &d0, &p0);
            r.after_keyframe(0, &d0, &[(0, p0)], v, &k, 1, &mut run_in_turn)
                .unwrap();
            fuse(v, &d1, &p1);
            r.after_keyframe(0, &d1, &[(7, p1)], v, &k, 1, &mut run_in_turn)
                .unwrap();
            assert_eq!(r.stats().refusions, 0);
            assert_eq!(r.kept.len(), 1);
            assert_eq!(r.kept[0].frame_index, 7);
        });
    }

    #[test]
    fn off_unless_keyframes_are_kept_and_fused() {
        assert!(Refusion::new(&TsdfConfig::default()).is_none());
        let mut c = settings(4);
        assert!(Refusion::new(&c).is_some());
        c.enabled = false;
        assert!(Refusion::new(&c).is_none());
    }
}
