//! Run configuration: TOML files with presets, strict keys and command-line
//! overrides.
//!
//! Resolution order: defaults (METHOD.md) → preset (`replica`, `tum`,
//! `scannet`, `7scenes`, `synthetic`, `mcu`, `desktop`; chosen on the command line or by a
//! top-level `preset = "..."` in the file) → the TOML file → `--set key=value`
//! overrides. Every table rejects unknown keys; errors name the file (or
//! `<command line>`), the line and the key. `qqslam config --preset tum` prints
//! a complete, resolved file.
//!
//! Units: metres, seconds, pixels; learning rates are Adam step sizes.

pub mod slam;

use crate::dataset::Format;
use crate::error::{Error, Result};
use qqslam_core::encoding::{QueryConfig, TsdfMode};
use qqslam_core::scene::SceneConfig;
use qqslam_core::slam::{KeyframeStoreConfig, SlamConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The names of the built-in presets.
pub const PRESETS: [&str; 10] = [
    "replica",
    "tum",
    "icl",
    "scannet",
    "7scenes",
    "synthetic",
    "mcu-256k",
    "mcu",
    "mcu-1m",
    "desktop",
];

/// The TOML text of a built-in preset: the keys it changes from the defaults.
#[must_use]
pub fn preset_text(name: &str) -> Option<&'static str> {
    Some(match name {
        "replica" => include_str!("../../presets/replica.toml"),
        "tum" => include_str!("../../presets/tum.toml"),
        "icl" => include_str!("../../presets/icl.toml"),
        "scannet" => include_str!("../../presets/scannet.toml"),
        "7scenes" => include_str!("../../presets/7scenes.toml"),
        "synthetic" => include_str!("../../presets/synthetic.toml"),
        "mcu-256k" => include_str!("../../presets/mcu-256k.toml"),
        "mcu" => include_str!("../../presets/mcu.toml"),
        "mcu-1m" => include_str!("../../presets/mcu-1m.toml"),
        "desktop" => include_str!("../../presets/desktop.toml"),
        _ => return None,
    })
}

/// The complete configuration of a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// The preset this configuration starts from (one of [`PRESETS`]); in a file,
    /// selects the base that the file's keys override.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// `paper`: the method exactly as the paper describes it, none of qqslam's
    /// additions (the overlay `std-runtime/presets/method-paper.toml`, applied
    /// after the preset and before the file's other keys); absent: qqslam's
    /// defaults.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub method: Option<Method>,
    /// Seed of every random choice (ray sampling, initialisation).
    pub seed: u64,
    /// Input data.
    pub dataset: DatasetConfig,
    /// Axis-aligned scene bound in world coordinates.
    pub bound: BoundConfig,
    /// Quantized query encoding (coordinate grid, one-blob, hash grid).
    pub encoding: EncodingConfig,
    /// Vector quantization codebook.
    pub codebook: CodebookConfig,
    /// TSDF prior.
    pub tsdf: TsdfConfig,
    /// SDF and colour networks.
    pub network: NetworkConfig,
    /// Volume rendering along rays.
    pub rendering: RenderingConfig,
    /// Loss weights.
    pub loss: LossConfig,
    /// Camera tracking.
    pub tracking: TrackingConfig,
    /// Mapping / bundle adjustment and keyframes.
    pub mapping: MappingConfig,
    /// Mesh extraction.
    pub mesh: MeshConfig,
    /// Evaluation.
    pub eval: EvalConfig,
    /// How the runtime uses its threads.
    pub runtime: RuntimeConfig,
}

/// Which method a configuration starts from (see [`Config::method`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// qqslam's defaults, with its additions to the paper.
    Qqslam,
    /// The paper's method only.
    Paper,
}

impl Method {
    /// The overlay's TOML text (`None`: nothing changes).
    #[must_use]
    pub fn overlay(self) -> Option<&'static str> {
        match self {
            Self::Qqslam => None,
            Self::Paper => Some(include_str!("../../presets/method-paper.toml")),
        }
    }
}

/// How tracking and mapping share the machine's threads (`qqslam run`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Schedule {
    /// One step at a time, each step's rays split over all threads.
    RayParallel,
    /// Tracking and mapping on a thread each, mapping one keyframe behind
    /// (`--threads` then only sets the first frame's initialisation), the
    /// tracker also using the mapper's core while it idles; the default: faster
    /// than `ray-parallel` on the 2-core machine it was measured on, and more
    /// accurate there (README, "Using the `qqslam` tool").
    #[default]
    Concurrent,
}

/// Runtime settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RuntimeConfig {
    /// SLAM schedule (`ray-parallel` or `concurrent`; reconstruction is always ray-parallel).
    pub schedule: Schedule,
    /// Threads the tracker splits its rays over in the `concurrent` schedule
    /// while the mapping thread is idle (1..=64); while it maps a keyframe the
    /// tracker keeps to one. Tracking results do not depend on this.
    pub tracking_threads: usize,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            schedule: Schedule::default(),
            tracking_threads: 2,
        }
    }
}

/// Input data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    /// Layout (`tum`, `replica`, `scannet`, `7scenes`, `icl`); auto-detected when absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub format: Option<Format>,
    /// Integer image downscale factor (1 = full resolution).
    pub downscale: u32,
    /// Pixels cropped from every border after downscaling.
    pub crop: u32,
    /// Maximum colour/depth/pose timestamp difference for TUM association, s.
    pub max_dt: f64,
    /// Override of the layout's depth scale (raw units per metre).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub depth_scale: Option<f32>,
    /// Drop TUM colour frames without depth within `max_dt` instead of failing.
    pub skip_unassociated: bool,
    /// Undistort images whose lens distortion the layout knows (TUM freiburg 1 and 2).
    pub undistort: bool,
    /// Colour camera intrinsics `[fx, fy, cx, cy]` (stored colour pixels) when
    /// colour is not registered to depth: colour is resampled into the depth
    /// camera's pixel grid on load. Absent: the layout's (7-Scenes: the Kinect's
    /// colour camera, fx 525), else none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub color_intrinsics: Option<[f32; 4]>,
    /// Resample colour into the depth camera when a colour camera is known
    /// (`color_intrinsics` or the layout's); false keeps the stored colour.
    pub register_color: bool,
    /// Use every n-th frame (1 = all).
    pub stride: usize,
    /// Stop after this many frames (0 = all).
    pub max_frames: usize,
}

impl Default for DatasetConfig {
    /// The loader's defaults, every frame.
    fn default() -> Self {
        let o = crate::dataset::LoadOptions::default();
        Self {
            format: o.format,
            downscale: o.downscale,
            crop: o.crop,
            max_dt: o.max_dt,
            depth_scale: o.depth_scale,
            skip_unassociated: o.skip_unassociated,
            undistort: o.undistort,
            color_intrinsics: o.color_intrinsics,
            register_color: o.register_color,
            stride: 1,
            max_frames: 0,
        }
    }
}

/// Axis-aligned scene bound, metres, world frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoundConfig {
    /// Lower corner `[x, y, z]`.
    pub min: [f32; 3],
    /// Upper corner `[x, y, z]`.
    pub max: [f32; 3],
    /// Ignore `min`/`max` and estimate the bound from the first frame: the box of
    /// its back-projected depth and camera centre, grown by `margin` on every side.
    pub auto: bool,
    /// Margin of the estimated bound, metres.
    pub margin: f32,
}

impl BoundConfig {
    /// The box `min`..`max` (with `auto`, a run replaces it by the first
    /// frame's).
    #[must_use]
    pub fn configured(&self) -> qqslam_core::encoding::SceneBound {
        qqslam_core::encoding::SceneBound::new(self.min, self.max)
    }
}

impl Default for BoundConfig {
    fn default() -> Self {
        // The synthetic room (qqslam synth) padded by 0.1 m.
        Self {
            min: [-1.7, -1.6, -0.1],
            max: [1.7, 1.6, 2.6],
            auto: false,
            margin: 1.0,
        }
    }
}

/// Quantized query encoding (METHOD.md, "Scene representation" 1-3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncodingConfig {
    /// Snap coordinates to the fine grid before encoding.
    pub quantize_coordinates: bool,
    /// Vertices per axis of the coordinate quantization grid over the bound.
    pub quantization_resolution: u32,
    /// One-blob bins per axis.
    pub oneblob_bins: u32,
    /// Hash grid levels.
    pub hash_levels: u32,
    /// Features per hash grid level.
    pub hash_features_per_level: u32,
    /// log2 of the hash table size per level (16; 19 for large scenes).
    pub hash_log2_table_size: u32,
    /// Coarsest hash grid resolution.
    pub hash_base_resolution: u32,
    /// Finest hash grid voxel, metres (finest resolution = extent / voxel).
    pub voxel: f32,
    /// Hash table entries start uniform in `[-init_range, init_range]`.
    pub hash_init_range: f32,
}

impl Default for EncodingConfig {
    /// The core's query defaults ([`QueryConfig::default`]).
    fn default() -> Self {
        let q = QueryConfig::default();
        Self {
            quantize_coordinates: q.quantize_coords,
            quantization_resolution: q.coord_resolution,
            oneblob_bins: q.oneblob_bins,
            hash_levels: q.grid.levels,
            hash_features_per_level: qqslam_core::encoding::hashgrid::FEATURES_PER_LEVEL as u32,
            hash_log2_table_size: q.grid.log2_table_size,
            hash_base_resolution: q.grid.base_resolution,
            voxel: QueryConfig::DEFAULT_VOXEL,
            hash_init_range: q.grid.init_range,
        }
    }
}

/// Vector quantization (METHOD.md 4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CodebookConfig {
    /// Quantize the hash feature with the codebook (false = ablation without VQ).
    pub enabled: bool,
    /// Number of codes B.
    pub size: u32,
    /// Code dimension (must equal hash_levels * hash_features_per_level).
    pub dim: u32,
    /// Commitment weight lambda in L_g.
    pub commitment: f32,
    /// Initialise codes Bernoulli(0.5) in {0, 1} (false = uniform, the ablation).
    pub bernoulli_init: bool,
}

impl Default for CodebookConfig {
    /// The core's defaults.
    fn default() -> Self {
        let q = QueryConfig::default();
        Self {
            enabled: q.use_codebook,
            size: q.codebook.codes,
            dim: q.codebook.dim,
            commitment: q.codebook.lambda,
            bernoulli_init: q.codebook.init == qqslam_core::encoding::CodeInit::Bernoulli,
        }
    }
}

/// TSDF prior (METHOD.md 5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TsdfConfig {
    /// Feed the TSDF prior to the SDF network.
    pub enabled: bool,
    /// Grid resolution per axis over the bound.
    pub resolution: u32,
    /// Truncation distance in voxels.
    pub truncation_voxels: f32,
    /// Apply tanh to the interpolated TSDF before the network.
    pub tanh: bool,
    /// Sample the prior at the continuous point instead of the quantized one
    /// (the paper's ablation "w/o TSDF1").
    pub continuous: bool,
    /// Feed the prior to the SDF network (false: the paper's "w/o TSDF" while
    /// the volume is still fused, for the observed-pixel mask and mesh culling;
    /// `enabled = false` drops both).
    pub network_input: bool,
    /// Re-fuse the TSDF with refined poses after bundle adjustment.
    pub refuse_with_refined_poses: bool,
    /// Fuse every frame at its tracked pose, as the paper does (false: only
    /// keyframes); `qqslam run` then needs `runtime.schedule = "ray-parallel"`.
    pub fuse_every_frame: bool,
    /// Keep the depth images of this many most recent keyframes and re-fuse
    /// each of them whenever a later bundle adjustment moves it, as the paper
    /// redoes its fusion (0: a keyframe is re-fused once, after its own
    /// adjustment). Costs width x height x 4 bytes per kept keyframe.
    pub refuse_moved_keyframes: u32,
    /// How far (m) a kept keyframe's camera centre must move before it is
    /// re-fused.
    pub refuse_translation: f32,
    /// How far (degrees) a kept keyframe must turn before it is re-fused.
    pub refuse_rotation_degrees: f32,
    /// At most this many re-fusions after each keyframe's bundle adjustment,
    /// the keyframes that moved most first (bounds the time per keyframe).
    pub refuse_per_keyframe: u32,
}

impl Default for TsdfConfig {
    /// The core's defaults.
    fn default() -> Self {
        let c = SlamConfig::default();
        let q = c.scene.query;
        Self {
            enabled: q.tsdf != TsdfMode::Off && c.fuse_tsdf,
            resolution: q.tsdf_volume.resolution,
            truncation_voxels: q.tsdf_volume.truncation_voxels,
            tanh: q.tsdf_tanh,
            continuous: q.tsdf == TsdfMode::Continuous,
            network_input: q.tsdf != TsdfMode::Off,
            refuse_with_refined_poses: c.refuse_tsdf,
            fuse_every_frame: c.fuse_every_frame,
            refuse_moved_keyframes: 0,
            refuse_translation: 0.005,
            refuse_rotation_degrees: 0.5,
            refuse_per_keyframe: 4,
        }
    }
}

/// Networks (METHOD.md 6; bias-free, ReLU hidden layers).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetworkConfig {
    /// Hidden width of the SDF network f_s.
    pub sdf_hidden: u32,
    /// Geometry feature size output by f_s (besides the SDF).
    pub geometry_features: u32,
    /// Hidden width of the colour network f_c.
    pub color_hidden: u32,
    /// Hidden layers of the colour network.
    pub color_hidden_layers: u32,
}

impl Default for NetworkConfig {
    /// The core's defaults.
    fn default() -> Self {
        let s = SceneConfig::default();
        Self {
            sdf_hidden: s.sdf_hidden as u32,
            geometry_features: s.geo_features as u32,
            color_hidden: s.rgb_hidden as u32,
            color_hidden_layers: 2,
        }
    }
}

/// Volume rendering along rays (METHOD.md "Rendering").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderingConfig {
    /// Near plane, metres.
    pub near: f32,
    /// Far plane, metres.
    pub far: f32,
    /// Stratified samples over [near, far].
    pub stratified_samples: u32,
    /// Extra samples around the measured depth.
    pub surface_samples: u32,
    /// Half-width of the surface sampling band, metres.
    pub surface_range: f32,
    /// SDF truncation tr, metres.
    pub truncation: f32,
    /// When > 0, stratified samples of rays with a measured depth d stop at
    /// min(far, d + depth_margin) (metres; 0: over [near, far] as in the paper).
    pub depth_margin: f32,
    /// Rays evaluated together (sizes the per-chunk scratch memory).
    pub chunk_rays: u32,
}

impl Default for RenderingConfig {
    /// The core's defaults, but for the near plane: at the camera, as Co-SLAM's
    /// configs (the core's 0.1 m suits a device that never sees closer).
    fn default() -> Self {
        let s = SceneConfig::default();
        Self {
            near: 0.0,
            far: s.sampling.far,
            stratified_samples: s.sampling.stratified as u32,
            surface_samples: s.sampling.surface as u32,
            surface_range: s.sampling.surface_range,
            truncation: s.truncation,
            depth_margin: s.sampling.depth_margin,
            chunk_rays: s.chunk_rays as u32,
        }
    }
}

/// Loss weights (METHOD.md "Losses").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    /// Colour MSE weight.
    pub color: f32,
    /// Depth MSE weight.
    pub depth: f32,
    /// Quantization loss L_g weight.
    pub quantization: f32,
    /// Codebook diversity L_e weight (enters with a minus sign: maximised).
    pub diversity: f32,
    /// SDF loss in the truncation band.
    pub sdf: f32,
    /// Free-space loss.
    pub free_space: f32,
}

impl Default for LossConfig {
    /// The core's defaults.
    fn default() -> Self {
        let l = SceneConfig::default().loss;
        Self {
            color: l.rgb,
            depth: l.depth,
            quantization: l.commitment,
            diversity: l.diversity,
            sdf: l.sdf,
            free_space: l.free_space,
        }
    }
}

/// Tracking (METHOD.md "SLAM loop").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackingConfig {
    /// Iterations per frame.
    pub iterations: u32,
    /// Rays per iteration.
    pub rays: u32,
    /// Pixels excluded at every border when sampling rays.
    pub border: u32,
    /// Adam step size on the rotation (se(3) tangent).
    pub lr_rotation: f32,
    /// Adam step size on the translation.
    pub lr_translation: f32,
    /// Initialise with the constant-velocity model.
    pub constant_velocity: bool,
    /// The step size decays geometrically over a frame's iterations to this
    /// fraction of `lr_*` (1: constant).
    pub lr_final_ratio: f32,
    /// Frame interval (s) `lr_*` are set for: a frame `dt` after the previous
    /// one (dataset timestamps) tracks with the rates times
    /// `(dt / reference_interval)^2`, within `1 / max_lr_scale ..= max_lr_scale`
    /// (intervals within 10% of it keep the rates; 0: no scaling). The error of
    /// the constant-velocity guess grows as dt^2, so 10 Hz and 30 Hz input run
    /// with the same configuration.
    pub reference_interval: f32,
    /// Bound on the learning-rate scale of `reference_interval` (at least 1).
    pub max_lr_scale: f32,
    /// Also scale `iterations` by `dt / reference_interval` (at most 64): the
    /// same tracking work per second of input.
    pub scale_iterations: bool,
    /// End a frame's tracking once its lowest loss has not fallen by more than
    /// `stop_tolerance` (relative) for this many iterations (0: run every
    /// iteration).
    pub stop_patience: u32,
    /// Relative loss decrease that counts as progress for `stop_patience` (0..1).
    pub stop_tolerance: f32,
    /// Stratified samples per tracking ray (0: `rendering.stratified_samples`,
    /// which is also the most allowed); the near-surface samples stay
    /// `rendering.surface_samples`.
    pub stratified_samples: u32,
    /// When positive, tracking's stratified samples end `depth_margin` metres
    /// behind the ray's measured depth instead of at `rendering.far` (0: as
    /// `rendering.depth_margin`).
    pub depth_margin: f32,
    /// Iterations for the second frame, which has no motion estimate yet
    /// (`iterations..=64`; 0: `iterations`).
    pub warmup_iterations: u32,
    /// Fresh pixels and sample depths every iteration (else one set per frame,
    /// re-cast from the current pose, so iterations' losses are comparable).
    pub resample_rays: bool,
    /// When bundle adjustment moves a keyframe, move the previous pose of the
    /// constant-velocity model with it (ray-parallel schedule; the concurrent
    /// one extrapolates tracked poses only).
    pub refined_motion_model: bool,
    /// Track on pixels whose surface the map has observed only: a pixel whose
    /// depth lands where no keyframe's TSDF reached is drawn again (up to 8
    /// times), because the map predicts nothing there yet.
    pub observed_only: bool,
    /// A frame whose best loss exceeds 20 times the running average, or with
    /// depth on fewer than 5% of its rays, is taken as diverged and keeps the
    /// constant-velocity guess (false: it keeps its tracked pose).
    pub divergence_fallback: bool,
}

impl Default for TrackingConfig {
    /// The core's defaults.
    fn default() -> Self {
        let c = SlamConfig::default();
        let t = c.tracking;
        Self {
            iterations: t.iterations as u32,
            rays: t.rays as u32,
            border: t.border,
            lr_rotation: t.adam.lr_rotation,
            lr_translation: t.adam.lr_translation,
            constant_velocity: c.constant_velocity,
            lr_final_ratio: t.lr_final_ratio,
            reference_interval: t.reference_interval,
            max_lr_scale: t.max_lr_scale,
            scale_iterations: t.scale_iterations,
            stop_patience: t.stop_patience as u32,
            stop_tolerance: t.stop_tolerance,
            stratified_samples: t.stratified_samples as u32,
            depth_margin: t.depth_margin,
            warmup_iterations: t.warmup_iterations as u32,
            resample_rays: t.resample_rays,
            refined_motion_model: c.refined_motion_model,
            observed_only: t.observed_only,
            divergence_fallback: true,
        }
    }
}

/// Mapping, bundle adjustment and keyframes (METHOD.md "SLAM loop").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MappingConfig {
    /// Iterations of the first-frame map initialisation.
    pub first_iterations: u32,
    /// Rays per iteration of the initialisation.
    pub first_rays: u32,
    /// Iterations per mapping cycle.
    pub iterations: u32,
    /// Rays per mapping iteration.
    pub rays: u32,
    /// Run mapping every n frames.
    pub every: u32,
    /// Take a keyframe every n frames.
    pub keyframe_every: u32,
    /// Share of a keyframe's pixels kept as rays.
    pub keyframe_pixel_fraction: f32,
    /// Capacity of the keyframe ray store, rays.
    pub keyframe_capacity: u32,
    /// Keyframe slots (poses kept for bundle adjustment).
    pub max_keyframes: u32,
    /// Adam step size of grid, codebook and networks.
    pub lr: f32,
    /// Adam step size of the keyframe poses.
    pub lr_pose: f32,
    /// Adam beta1.
    pub adam_beta1: f32,
    /// Adam beta2.
    pub adam_beta2: f32,
    /// Update keyframe poses every n mapping iterations.
    pub pose_step_every: u32,
    /// Fewest rays of the newest keyframe in each mapping iteration (the rest
    /// are drawn from the whole keyframe store; Co-SLAM's `min_pixels_cur`).
    pub min_current_rays: u32,
    /// Colour loss below which an iteration counts as converged.
    pub convergence_threshold: f32,
}

impl Default for MappingConfig {
    /// The core's defaults, but for the sizes a desktop affords and the
    /// first-frame iterations.
    fn default() -> Self {
        let c = SlamConfig::default();
        let (b, grid) = (c.bundle, c.rates.grid);
        Self {
            // Below METHOD.md's 200-1000 so that the first frame is tracked
            // within seconds on 2 cores; on real 7-Scenes frames the ATE stays
            // within the seed spread of 500 (docs/RESULTS.md).
            first_iterations: 100,
            first_rays: b.rays as u32,
            iterations: b.iterations as u32,
            rays: b.rays as u32,
            every: c.keyframe_every,
            keyframe_every: c.keyframe_every,
            keyframe_pixel_fraction: c.keyframes.pixel_fraction,
            keyframe_capacity: KeyframeStoreConfig::DESKTOP.max_rays as u32,
            max_keyframes: KeyframeStoreConfig::DESKTOP.max_keyframes as u32,
            lr: grid.lr,
            lr_pose: b.pose_adam.lr_translation,
            adam_beta1: grid.beta1,
            adam_beta2: grid.beta2,
            pose_step_every: b.pose_every as u32,
            min_current_rays: b.min_current_rays as u32,
            convergence_threshold: c.tracking.converged_rgb,
        }
    }
}

/// Mesh extraction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshConfig {
    /// Marching-cubes voxel of the final mesh, metres.
    pub voxel: f32,
    /// Voxel of preview meshes, metres.
    pub preview_voxel: f32,
    /// Colour vertices by codebook id instead of f_c.
    pub color_by_code: bool,
    /// Keep only the surface the cameras measured in `mesh.ply` (see
    /// [`crate::mesh::cull`]): a vertex stays if the TSDF prior observed it (when
    /// the TSDF is on) and one of the culling views measured a depth within
    /// `cull_band` of it; a face stays if its three vertices do.
    pub cull: bool,
    /// Every n-th processed frame (its final pose, its depth image read again) is a
    /// culling view; the default equals `mapping.keyframe_every`'s.
    pub cull_stride: u32,
    /// Largest distance between a vertex and a culling view's measured depth along
    /// that view's optical axis, metres.
    pub cull_band: f32,
}

impl Default for MeshConfig {
    fn default() -> Self {
        Self {
            voxel: 0.02,
            preview_voxel: 0.05,
            color_by_code: false,
            cull: true,
            cull_stride: 5,
            cull_band: 0.05,
        }
    }
}

/// Evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Points sampled on each mesh.
    pub samples: u32,
    /// Completion-ratio threshold, metres.
    pub threshold: f32,
    /// Trajectory association tolerance, seconds.
    pub max_dt: f64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            samples: 200_000,
            threshold: 0.05,
            max_dt: 0.01,
        }
    }
}

impl Config {
    /// A built-in preset (see [`PRESETS`]): the defaults overlaid with the
    /// preset's file from `std-runtime/presets/`.
    pub fn preset(name: &str) -> Result<Self> {
        let Some(text) = preset_text(name) else {
            return Err(Error::Config {
                path: PathBuf::from("<command line>"),
                msg: format!(
                    "unknown preset `{name}` (expected one of {})",
                    PRESETS.join(", ")
                ),
            });
        };
        let origin = format!("<preset {name}>");
        let mut value = toml::Value::try_from(Self::default()).expect("config serialises");
        overlay_builtin(&mut value, text, &origin)?;
        let mut c: Self = value
            .try_into()
            .map_err(|e: toml::de::Error| Error::Config {
                path: PathBuf::from(&origin),
                msg: e.to_string(),
            })?;
        c.preset = Some(name.to_string());
        Ok(c)
    }

    /// Resolves preset, file and `key=value` overrides (see the module docs).
    pub fn resolve(
        preset: Option<&str>,
        file: Option<&Path>,
        overrides: &[String],
    ) -> Result<Self> {
        let text = file.map(crate::io::read_text).transpose()?;
        Self::resolve_text(preset, file.zip(text.as_deref()), overrides)
    }

    /// [`Self::resolve`] with the configuration file given as `(path, text)`.
    pub fn resolve_text(
        preset: Option<&str>,
        file: Option<(&Path, &str)>,
        overrides: &[String],
    ) -> Result<Self> {
        let cmdline = PathBuf::from("<command line>");
        let (file, file_text) = (file.map(|f| f.0), file.map(|f| f.1));
        let file_table = match file.zip(file_text) {
            Some((path, text)) => {
                let cfg_err = |e: toml::de::Error| Error::Config {
                    path: path.to_path_buf(),
                    msg: e.to_string(),
                };
                // Strict pass over the file alone: unknown keys and bad types are
                // reported with this file's line numbers.
                let _: Config = toml::from_str(text).map_err(cfg_err)?;
                Some((path, toml::from_str::<toml::Table>(text).map_err(cfg_err)?))
            }
            None => None,
        };
        let file_preset = file_table
            .as_ref()
            .and_then(|(_, t)| t.get("preset"))
            .and_then(|v| v.as_str())
            .map(str::to_string);
        let base = match preset.map(str::to_string).or(file_preset) {
            Some(p) => Self::preset(&p).map_err(|e| match (e, file) {
                (Error::Config { msg, .. }, Some(f)) if preset.is_none() => Error::Config {
                    path: f.to_path_buf(),
                    msg: format!("key `preset`: {msg}"),
                },
                (e, _) => e,
            })?,
            None => Self::default(),
        };
        let mut value = toml::Value::try_from(&base).expect("config serialises");
        // The method, and where it was given: the last `--set method=...`,
        // else the file's `method`.
        let method_override = overrides.iter().rev().find_map(|o| {
            o.split_once('=')
                .filter(|(k, _)| k.trim() == "method")
                .map(|(_, v)| (v.trim().trim_matches('"').to_string(), cmdline.clone()))
        });
        let file_method = file_table.as_ref().and_then(|(path, t)| {
            t.get("method")
                .and_then(|v| v.as_str())
                .map(|m| (m.to_string(), path.to_path_buf()))
        });
        if let Some((name, from)) = method_override.or(file_method) {
            let method: Method =
                toml::Value::String(name.clone())
                    .try_into()
                    .map_err(|_| Error::Config {
                        path: from,
                        msg: format!("key `method` = \"{name}\": must be `qqslam` or `paper`"),
                    })?;
            if let Some(text) = method.overlay() {
                overlay_builtin(&mut value, text, &format!("<method {name}>"))?;
            }
        }
        if let Some((_, t)) = &file_table {
            merge(&mut value, toml::Value::Table(t.clone()));
        }
        for o in overrides {
            let (key, val) = o.split_once('=').ok_or_else(|| Error::Config {
                path: cmdline.clone(),
                msg: format!("override `{o}` is not KEY=VALUE"),
            })?;
            let key = key.trim();
            let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {}", val.trim()))
                .map(|mut t| t.remove("v").unwrap())
                .unwrap_or_else(|_| toml::Value::String(val.trim().to_string()));
            let mut nested = parsed;
            for part in key.rsplit('.') {
                let mut t = toml::Table::new();
                t.insert(part.to_string(), nested);
                nested = toml::Value::Table(t);
            }
            let mut probe = value.clone();
            merge(&mut probe, nested);
            let _: Config =
                probe
                    .clone()
                    .try_into()
                    .map_err(|e: toml::de::Error| Error::Config {
                        path: cmdline.clone(),
                        msg: format!("override of key `{key}`: {}", e.message()),
                    })?;
            value = probe;
        }
        let cfg: Config = value
            .try_into()
            .map_err(|e: toml::de::Error| Error::Config {
                path: file.map_or(cmdline.clone(), Path::to_path_buf),
                msg: e.to_string(),
            })?;
        if let Err(bad) = cfg.check() {
            // Blame where the value came from: the last override touching the
            // key, else the file if it sets it, else the preset.
            let key_of = |o: &String| o.split_once('=').map_or("", |(k, _)| k.trim()).to_string();
            let by_override = overrides
                .iter()
                .rev()
                .find(|o| bad.keys().any(|k| keys_overlap(&key_of(o), k)));
            let in_file = file_table
                .as_ref()
                .filter(|(_, t)| bad.keys().any(|k| table_has(t, k)));
            if bad.key == CORE_RULE {
                // The core does not say which key: name every source.
                let mut from: Vec<String> = file.iter().map(|f| f.display().to_string()).collect();
                from.extend(overrides.iter().map(|o| format!("`--set {o}`")));
                let from = if from.is_empty() {
                    match &cfg.preset {
                        Some(p) => format!("preset `{p}`"),
                        None => "the built-in defaults".to_string(),
                    }
                } else {
                    from.join(", ")
                };
                return Err(Error::Config {
                    path: file.map_or(cmdline, Path::to_path_buf),
                    msg: format!("{bad} (configuration from {from})"),
                });
            }
            return Err(match (by_override, in_file) {
                (Some(o), _) => Error::Config {
                    path: cmdline,
                    msg: format!("{bad} (set by `--set {o}`)"),
                },
                (None, Some((path, _))) => Error::Config {
                    path: path.to_path_buf(),
                    msg: bad.to_string(),
                },
                (None, None) => Error::Config {
                    path: PathBuf::from(match &cfg.preset {
                        Some(p) => format!("<preset {p}>"),
                        None => "<built-in defaults>".to_string(),
                    }),
                    msg: bad.to_string(),
                },
            });
        }
        Ok(cfg)
    }

    /// Loads a TOML file (with its own `preset`, if any).
    pub fn load(path: &Path) -> Result<Self> {
        Self::resolve(None, Some(path), &[])
    }

    /// Checks value ranges and the settings the core cannot honour; the error
    /// names the key, its value and the allowed range, and blames `path`.
    pub fn validate(&self, path: &Path) -> Result<()> {
        self.check().map_err(|bad| Error::Config {
            path: path.to_path_buf(),
            msg: bad.to_string(),
        })
    }

    /// The first setting out of range, if any (see [`OutOfRange`]): the
    /// runtime's own rules ([`Self::check_runtime_keys`]), then the core's
    /// ([`qqslam_core::slam::SlamConfig::validate`]) on the configuration built
    /// over `bound.min`/`max`, so that whatever `qqslam config` accepts a run
    /// accepts.
    pub fn check(&self) -> std::result::Result<(), OutOfRange> {
        slam::checked_slam_config(self, self.bound.configured()).map(drop)
    }

    /// The rules of the keys the core does not see (datasets, meshes,
    /// evaluation, threads) or sees only through a derived value.
    pub fn check_runtime_keys(&self) -> std::result::Result<(), OutOfRange> {
        let d = &self.dataset;
        at_least("dataset.downscale", d.downscale, 1)?;
        at_least("dataset.stride", d.stride, 1)?;
        positive("dataset.max_dt", d.max_dt, "s")?;
        if let Some(s) = d.depth_scale {
            positive("dataset.depth_scale", s, "raw units per metre")?;
        }
        if let Some(c @ [fx, fy, cx, cy]) = d.color_intrinsics {
            let focal_ok = fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0;
            if !(focal_ok && cx.is_finite() && cy.is_finite()) {
                return Err(OutOfRange::new(
                    "dataset.color_intrinsics",
                    format!("{c:?}"),
                    "[fx, fy, cx, cy] in colour pixels: fx, fy finite and > 0, cx, cy finite",
                ));
            }
        }
        let b = &self.bound;
        if !(b.margin.is_finite() && b.margin >= 0.0) {
            return Err(OutOfRange::new(
                "bound.margin",
                b.margin,
                "finite and >= 0 m",
            ));
        }
        let e = &self.encoding;
        // The finest hash grid resolution is the bound's extent over this.
        positive("encoding.voxel", e.voxel, "m")?;
        if e.hash_features_per_level != 2 {
            return Err(OutOfRange::new(
                "encoding.hash_features_per_level",
                e.hash_features_per_level,
                "2 (the only supported width)",
            ));
        }
        if self.network.color_hidden_layers != 2 {
            return Err(OutOfRange::new(
                "network.color_hidden_layers",
                self.network.color_hidden_layers,
                "2 (the colour network's fixed depth)",
            ));
        }
        let t = &self.tsdf;
        let non_negative = |key: &'static str, v: f32, unit: &str| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(OutOfRange::new(key, v, &format!("finite and >= 0 {unit}")))
            }
        };
        non_negative("tsdf.refuse_translation", t.refuse_translation, "m")?;
        non_negative(
            "tsdf.refuse_rotation_degrees",
            t.refuse_rotation_degrees,
            "degrees",
        )?;
        if t.refuse_moved_keyframes > 0 {
            at_least("tsdf.refuse_per_keyframe", t.refuse_per_keyframe, 1)?;
            if !t.refuse_with_refined_poses {
                return Err(OutOfRange::new(
                    "tsdf.refuse_moved_keyframes",
                    t.refuse_moved_keyframes,
                    "0 while tsdf.refuse_with_refined_poses = false (a keyframe is \
                     kept at the pose its own adjustment refined)",
                )
                .related(&["tsdf.refuse_with_refined_poses"]));
            }
        }
        let m = &self.mesh;
        positive("mesh.voxel", m.voxel, "m")?;
        positive("mesh.preview_voxel", m.preview_voxel, "m")?;
        at_least("mesh.cull_stride", m.cull_stride, 1)?;
        positive("mesh.cull_band", m.cull_band, "m")?;
        in_range(
            "runtime.tracking_threads",
            self.runtime.tracking_threads,
            1,
            64,
        )?;
        let mp = &self.mapping;
        // The core sees only the larger of the two (its `bundle.rays`), and 0
        // first rays would mean "as many as `mapping.rays`" to it.
        at_least("mapping.first_rays", mp.first_rays, 1)?;
        at_least("mapping.rays", mp.rays, 1)?;
        if mp.every != mp.keyframe_every {
            return Err(OutOfRange::new(
                "mapping.every",
                mp.every,
                &format!(
                    "mapping.keyframe_every = {} (bundle adjustment runs at keyframes)",
                    mp.keyframe_every
                ),
            )
            .related(&["mapping.keyframe_every"]));
        }
        positive("eval.threshold", self.eval.threshold, "m")?;
        positive("eval.max_dt", self.eval.max_dt, "s")?;
        Ok(())
    }

    /// The value of the dotted `key` as the configuration holds it (a table as
    /// `k = v` pairs).
    #[must_use]
    pub fn value_text(&self, key: &str) -> String {
        let mut v = toml::Value::try_from(self).expect("config serialises");
        for part in key.split('.') {
            match v.get(part) {
                Some(inner) => v = inner.clone(),
                None => return String::new(),
            }
        }
        match v {
            toml::Value::Table(t) => t
                .iter()
                .map(|(k, v)| format!("{k} = {v}"))
                .collect::<Vec<_>>()
                .join(", "),
            v => v.to_string(),
        }
    }

    /// The configuration as TOML text.
    #[must_use]
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }

    /// Loader options from the `dataset` table.
    #[must_use]
    pub fn load_options(&self) -> crate::dataset::LoadOptions {
        crate::dataset::LoadOptions {
            format: self.dataset.format,
            downscale: self.dataset.downscale,
            crop: self.dataset.crop,
            max_dt: self.dataset.max_dt,
            depth_scale: self.dataset.depth_scale,
            skip_unassociated: self.dataset.skip_unassociated,
            undistort: self.dataset.undistort,
            color_intrinsics: self.dataset.color_intrinsics,
            register_color: self.dataset.register_color,
        }
    }
}

/// [`OutOfRange::key`] of a rule the core enforces without naming a key.
pub const CORE_RULE: &str = "configuration";

/// A setting out of range: its key, its value and what is allowed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutOfRange {
    /// The key at fault (dotted, `mapping.lr`).
    pub key: &'static str,
    /// Keys the rule compares it with (a wrong value may have come from one of them).
    pub related: &'static [&'static str],
    /// The value, as the configuration holds it.
    pub value: String,
    /// The allowed values.
    pub allowed: String,
}

impl OutOfRange {
    fn new(key: &'static str, value: impl std::fmt::Display, allowed: &str) -> Self {
        Self {
            key,
            related: &[],
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }

    /// A rule of the core that names no key, in the core's words.
    pub(crate) fn core(text: String) -> Self {
        Self {
            key: CORE_RULE,
            related: &[],
            value: String::new(),
            allowed: text,
        }
    }

    fn related(mut self, keys: &'static [&'static str]) -> Self {
        self.related = keys;
        self
    }

    /// The key and its related keys.
    pub fn keys(&self) -> impl Iterator<Item = &'static str> + '_ {
        std::iter::once(self.key).chain(self.related.iter().copied())
    }
}

impl std::fmt::Display for OutOfRange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.value.is_empty() {
            // A rule of the core, already worded by it.
            f.write_str(&self.allowed)
        } else {
            write!(
                f,
                "key `{}` = {}: must be {}",
                self.key, self.value, self.allowed
            )
        }
    }
}

fn positive<T>(key: &'static str, v: T, unit: &str) -> std::result::Result<(), OutOfRange>
where
    T: Into<f64> + Copy + std::fmt::Display,
{
    let x: f64 = v.into();
    if x.is_finite() && x > 0.0 {
        return Ok(());
    }
    let allowed = if unit.is_empty() {
        "finite and > 0".to_string()
    } else {
        format!("finite and > 0 {unit}")
    };
    Err(OutOfRange::new(key, v, &allowed))
}

fn at_least<T>(key: &'static str, v: T, min: T) -> std::result::Result<(), OutOfRange>
where
    T: PartialOrd + std::fmt::Display,
{
    if v >= min {
        return Ok(());
    }
    Err(OutOfRange::new(key, &v, &format!("at least {min}")))
}

fn in_range<T>(key: &'static str, v: T, lo: T, hi: T) -> std::result::Result<(), OutOfRange>
where
    T: PartialOrd + std::fmt::Display,
{
    if v >= lo && v <= hi {
        return Ok(());
    }
    Err(OutOfRange::new(key, &v, &format!("in {lo}..={hi}")))
}

/// Whether the dotted keys `a` and `b` are one, or one holds the other
/// (`bound` holds `bound.min`).
fn keys_overlap(a: &str, b: &str) -> bool {
    let inside = |inner: &str, outer: &str| {
        inner
            .strip_prefix(outer)
            .is_some_and(|rest| rest.starts_with('.'))
    };
    a == b || inside(a, b) || inside(b, a)
}

/// Whether `table` holds the dotted `key` (or a table containing it).
fn table_has(table: &toml::Table, key: &str) -> bool {
    let mut t = table;
    for part in key.split('.') {
        match t.get(part) {
            Some(toml::Value::Table(inner)) => t = inner,
            Some(_) => return true,
            None => return false,
        }
    }
    true
}

/// Overlays the built-in TOML `text` (a preset or a method) onto `value`;
/// `origin` names it in errors.
fn overlay_builtin(value: &mut toml::Value, text: &str, origin: &str) -> Result<()> {
    let table: toml::Table = toml::from_str(text).map_err(|e| Error::Config {
        path: PathBuf::from(origin),
        msg: e.to_string(),
    })?;
    merge(value, toml::Value::Table(table));
    Ok(())
}

/// Recursively overlays `over` onto `base` (tables merge, other values replace).
fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(bv) => merge(bv, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, o) => *b = o,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_roundtrip_through_toml() {
        for p in PRESETS {
            let c = Config::preset(p).unwrap();
            let back: Config = toml::from_str(&c.to_toml()).unwrap();
            assert_eq!(back, c, "{p}");
            c.validate(Path::new("x")).unwrap();
        }
        assert_eq!(Config::preset("tum").unwrap().dataset.crop, 8);
    }

    #[test]
    fn overrides_apply_and_unknown_override_keys_are_named() {
        let c = Config::resolve(Some("replica"), None, &["tracking.iterations=20".into()]).unwrap();
        assert_eq!(c.tracking.iterations, 20);
        assert_eq!(c.dataset.format, Some(Format::Replica));
        let e = Config::resolve(None, None, &["tracking.iterationz=3".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("iterationz") && e.contains("<command line>"),
            "{e}"
        );
    }

    #[test]
    fn preset_files_hold_only_known_keys() {
        for p in PRESETS {
            let text = preset_text(p).unwrap();
            // A strict parse of the file alone: an unknown key fails with its line.
            let alone: Config = toml::from_str(text).unwrap_or_else(|e| panic!("{p}: {e}"));
            assert_ne!(alone, Config::default(), "{p} changes nothing");
        }
        assert!(preset_text("nope").is_none());
    }

    #[test]
    fn method_paper_overlays_the_preset_and_yields_to_the_file() {
        let _: Config = toml::from_str(Method::Paper.overlay().unwrap()).unwrap();
        let paper = Config::resolve(Some("7scenes"), None, &["method=paper".into()]).unwrap();
        assert_eq!(paper.method, Some(Method::Paper));
        assert!(!paper.tracking.observed_only && paper.tracking.resample_rays);
        assert!(!paper.tracking.divergence_fallback && !paper.tracking.refined_motion_model);
        assert_eq!(paper.tracking.reference_interval, 0.0);
        assert!(!paper.tracking.scale_iterations);
        assert_eq!(paper.runtime.schedule, Schedule::RayParallel);
        assert!(paper.tsdf.fuse_every_frame);
        // The preset's own keys stay.
        assert_eq!(paper.dataset.format, Some(Format::SevenScenes));
        let core = slam::slam_config(&paper, paper.bound.configured()).unwrap();
        assert_eq!(core.tracking.warmup_iterations, core.tracking.iterations);
        assert!(core.divergence_ratio.is_infinite());
        assert_eq!(core.tracking.min_valid_depth, 0.0);
        // A file's keys, and `--set`, override the method's.
        let file = "method = \"paper\"\n[tracking]\nobserved_only = true\n";
        let c = Config::resolve_text(None, Some((Path::new("f.toml"), file)), &[]).unwrap();
        assert!(c.tracking.observed_only && c.tracking.resample_rays);
        let c = Config::resolve(
            None,
            None,
            &["method=paper".into(), "tracking.resample_rays=false".into()],
        )
        .unwrap();
        assert!(!c.tracking.resample_rays && !c.tracking.observed_only);
        let e = Config::resolve(None, None, &["method=papr".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("method") && e.contains("papr"), "{e}");
        // Blamed where it was given: the command line, not the file beside it.
        let e = Config::resolve_text(
            None,
            Some((Path::new("f.toml"), "[tracking]\niterations = 5\n")),
            &["method=papr".into()],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("<command line>") && !e.contains("f.toml"), "{e}");
        let e = Config::resolve_text(
            None,
            Some((Path::new("f.toml"), "method = \"papr\"\n")),
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("f.toml") && e.contains("papr"), "{e}");
        // qqslam's method is the defaults.
        let q = Config::resolve(Some("tum"), None, &["method=qqslam".into()]).unwrap();
        assert_eq!(Config { method: None, ..q }, Config::preset("tum").unwrap());
    }

    #[test]
    fn the_core_configuration_round_trips_through_toml() {
        for p in PRESETS {
            for method in ["qqslam", "paper"] {
                let c = Config::resolve(Some(p), None, &[format!("method={method}")]).unwrap();
                let core = slam::slam_config(&c, c.bound.configured()).unwrap();
                let text = toml::to_string(&core).unwrap();
                let back: SlamConfig = toml::from_str(&text).unwrap();
                assert_eq!(back, core, "{p} / {method}");
            }
        }
    }

    #[test]
    fn core_rules_name_the_toml_key_and_its_value() {
        for (set, want) in [
            (
                "tracking.iterations=0",
                "key `tracking.iterations` = 0: must be in 1..=64",
            ),
            (
                "mapping.max_keyframes=1",
                "key `mapping.max_keyframes` = 1: must be in 2..=65534",
            ),
            (
                "codebook.dim=30",
                "key `codebook.dim` = 30: must be twice the hash grid levels",
            ),
            ("rendering.far=-1", "key `rendering.far` = -1"),
        ] {
            let e = Config::resolve(None, None, &[set.into()])
                .unwrap_err()
                .to_string();
            assert!(e.contains(want) && e.contains(set), "{set}: {e}");
        }
    }

    #[test]
    fn tracking_threads_out_of_range_is_named() {
        let e = Config::resolve(None, None, &["runtime.tracking_threads=0".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("runtime.tracking_threads"), "{e}");
        let c = Config::resolve(None, None, &["runtime.tracking_threads=2".into()]).unwrap();
        c.validate(Path::new("x.toml")).unwrap();
    }

    #[test]
    fn refusion_settings_out_of_range_are_named() {
        let refused = |set: &[&str], needles: &[&str]| {
            let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
            let e = Config::resolve(None, None, &set).unwrap_err().to_string();
            for n in needles {
                assert!(e.contains(n), "{set:?}: {e}");
            }
        };
        refused(
            &["tsdf.refuse_translation=-0.01"],
            &["tsdf.refuse_translation", "-0.01"],
        );
        refused(
            &["tsdf.refuse_rotation_degrees=nan"],
            &["tsdf.refuse_rotation_degrees"],
        );
        refused(
            &[
                "tsdf.refuse_moved_keyframes=4",
                "tsdf.refuse_per_keyframe=0",
            ],
            &["tsdf.refuse_per_keyframe"],
        );
        refused(
            &[
                "tsdf.refuse_moved_keyframes=4",
                "tsdf.refuse_with_refined_poses=false",
            ],
            &[
                "tsdf.refuse_moved_keyframes",
                "tsdf.refuse_with_refined_poses",
            ],
        );
        let paper = Config::resolve(None, None, &["method=\"paper\"".into()]).unwrap();
        assert!(paper.tsdf.refuse_moved_keyframes > 0);
    }
}
