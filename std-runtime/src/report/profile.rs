//! Where a run's time went (`profile` in `metrics.json`): wall time per loop
//! phase and thread time per stage of the loss evaluations, and its table in
//! the run summary. The clocks that fill it are in `engine::profile`.

use qqslam_core::scene::Stage;
use qqslam_core::slam::Phase;
use serde::{Deserialize, Serialize};

/// Wall seconds per [`Phase`], summed over the threads that ran it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PhaseSeconds {
    /// [`Phase::Tracking`].
    pub tracking: f64,
    /// [`Phase::Fusion`].
    pub fusion: f64,
    /// [`Phase::KeyframeStore`].
    pub keyframe_store: f64,
    /// [`Phase::Mapping`].
    pub mapping: f64,
}

impl PhaseSeconds {
    pub(crate) fn slot(&mut self, phase: Phase) -> &mut f64 {
        match phase {
            Phase::Tracking => &mut self.tracking,
            Phase::Fusion => &mut self.fusion,
            Phase::KeyframeStore => &mut self.keyframe_store,
            Phase::Mapping => &mut self.mapping,
        }
    }

    /// Adds `other`'s seconds.
    pub fn add(&mut self, other: &Self) {
        self.tracking += other.tracking;
        self.fusion += other.fusion;
        self.keyframe_store += other.keyframe_store;
        self.mapping += other.mapping;
    }
}

/// Thread seconds per [`Stage`] of the loss evaluations (every thread of a
/// batch counted: on two threads a batch's stages sum to about twice its wall
/// time).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageSeconds {
    /// [`Stage::Encode`]: sample points and the quantized query.
    pub encode: f64,
    /// [`Stage::Networks`]: forward of both networks.
    pub networks: f64,
    /// [`Stage::Render`]: volume rendering, losses and their backward to samples.
    pub render: f64,
    /// [`Stage::NetworksBackward`].
    pub networks_backward: f64,
    /// [`Stage::EncodeBackward`]: codebook commitment, table scatter, point gradients.
    pub encode_backward: f64,
    /// [`Stage::PoseGradient`]: pose gradients from point gradients.
    pub pose_gradient: f64,
}

impl StageSeconds {
    /// The stages an evaluation runs; sampling and the optimiser step happen
    /// outside it (`None`).
    pub(crate) fn slot(&mut self, stage: Stage) -> Option<&mut f64> {
        match stage {
            Stage::Encode => Some(&mut self.encode),
            Stage::Networks => Some(&mut self.networks),
            Stage::Render => Some(&mut self.render),
            Stage::NetworksBackward => Some(&mut self.networks_backward),
            Stage::EncodeBackward => Some(&mut self.encode_backward),
            Stage::PoseGradient => Some(&mut self.pose_gradient),
            Stage::Sample | Stage::Optimizer => None,
        }
    }

    /// Name and seconds of each stage, in evaluation order.
    #[must_use]
    pub fn rows(&self) -> [(&'static str, f64); 6] {
        [
            ("encode", self.encode),
            ("networks", self.networks),
            ("render", self.render),
            ("networks backward", self.networks_backward),
            ("encode backward", self.encode_backward),
            ("pose gradient", self.pose_gradient),
        ]
    }

    /// Sum over the stages.
    #[must_use]
    pub fn total(&self) -> f64 {
        self.rows().iter().map(|r| r.1).sum()
    }

    /// Adds `other`'s seconds.
    pub fn add(&mut self, other: &Self) {
        self.encode += other.encode;
        self.networks += other.networks;
        self.render += other.render;
        self.networks_backward += other.networks_backward;
        self.encode_backward += other.encode_backward;
        self.pose_gradient += other.pose_gradient;
    }
}

/// The loss evaluations of one kind (tracking or mapping).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BatchProfile {
    /// Batches evaluated.
    pub batches: usize,
    /// Their wall seconds.
    pub seconds: f64,
    /// Their thread seconds per stage.
    pub stages: StageSeconds,
    /// Wall seconds of gradient zeroing and optimiser steps (mapping only).
    pub optimizer_seconds: f64,
}

impl BatchProfile {
    /// Adds `other`'s batches.
    pub fn add(&mut self, other: &Self) {
        self.batches += other.batches;
        self.seconds += other.seconds;
        self.stages.add(&other.stages);
        self.optimizer_seconds += other.optimizer_seconds;
    }
}

/// Where a run's time went (`profile` in `metrics.json`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Profile {
    /// Reading and decoding the frames, on the loader thread (it runs ahead of
    /// the loop, so this overlaps the phases).
    pub decode_seconds: f64,
    /// Seconds the loop waited for a decoded frame.
    pub frame_wait_seconds: f64,
    /// Wall seconds per loop phase, summed over the threads that ran it (the
    /// concurrent schedule tracks and maps at the same time).
    pub phases: PhaseSeconds,
    /// Re-fusion of keyframes that later adjustments moved (the runtime's).
    pub refusion_seconds: f64,
    /// Copies of the map for the tracker (concurrent schedule).
    pub snapshot_copy_seconds: f64,
    /// Tracking loss evaluations (inside [`PhaseSeconds::tracking`]).
    pub tracking: BatchProfile,
    /// Mapping loss evaluations and optimiser steps (inside [`PhaseSeconds::mapping`]).
    pub mapping: BatchProfile,
}

impl BatchProfile {
    /// `evaluations 70.1 s (encode 31%, ...)`: the stages as shares of their
    /// thread time.
    fn describe(&self) -> String {
        let total = self.stages.total();
        let shares: Vec<String> = self
            .stages
            .rows()
            .iter()
            .filter(|r| r.1 > 0.0)
            .map(|(name, t)| format!("{name} {:.0}%", 100.0 * t / total))
            .collect();
        format!(
            "{} evaluations {:.1} s ({} of their thread time)",
            self.batches,
            self.seconds,
            shares.join(", ")
        )
    }
}

impl Profile {
    /// The run summary's lines.
    #[must_use]
    pub fn lines(&self) -> Vec<String> {
        let p = &self.phases;
        let mut out = Vec::new();
        let tracking_rest = (p.tracking - self.tracking.seconds).max(0.0);
        out.push(format!(
            "tracking {:.1} s: {}; ray and sample draws, pose steps {:.1} s",
            p.tracking,
            self.tracking.describe(),
            tracking_rest
        ));
        let mapping_rest =
            (p.mapping - self.mapping.seconds - self.mapping.optimizer_seconds).max(0.0);
        out.push(format!(
            "mapping {:.1} s: {}; optimiser steps {:.1} s; ray and sample draws {:.1} s",
            p.mapping,
            self.mapping.describe(),
            self.mapping.optimizer_seconds,
            mapping_rest
        ));
        out.push(format!(
            "TSDF fusion {:.1} s, keyframe store {:.1} s, re-fusion of moved keyframes {:.1} s, map snapshots {:.1} s",
            p.fusion, p.keyframe_store, self.refusion_seconds, self.snapshot_copy_seconds
        ));
        out.push(format!(
            "frames decoded in {:.1} s on the loader thread; the loop waited {:.1} s for them",
            self.decode_seconds, self.frame_wait_seconds
        ));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_evaluation_stage_has_its_own_field() {
        let mut s = StageSeconds::default();
        let mut counted = 0;
        for (k, stage) in Stage::ALL.into_iter().enumerate() {
            if let Some(slot) = s.slot(stage) {
                *slot += (k + 1) as f64;
                counted += 1;
            }
        }
        assert_eq!(counted, 6);
        // Distinct fields: every value arrived once, none overwrote another.
        let mut got: Vec<f64> = s.rows().iter().map(|r| r.1).collect();
        got.sort_by(f64::total_cmp);
        assert_eq!(got, [2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
        let mut twice = s;
        twice.add(&s);
        assert_eq!(twice.total(), 2.0 * s.total());
    }
}
