//! The C ABI of qqslam: a whole SLAM system inside one caller-provided memory
//! block, behind an opaque handle.
//!
//! Usage from C (see `include/qqslam.h` and `tests/c/slam_smoke.c`):
//! `qqslam_config_default` → adjust fields → `qqslam_required_bytes` → allocate
//! that many bytes (any alignment) → `qqslam_create` → optionally
//! `qqslam_set_first_pose` → `qqslam_push_frame_u16` / `_f32` per frame →
//! `qqslam_get_pose`, `qqslam_query`. The handle lives inside the block and owns
//! nothing else: free the block to discard it (there is no destroy function).
//!
//! Rules of the boundary: only plain C structs, arrays and integers cross it;
//! every pointer is checked for NULL and alignment and every length against the
//! configuration; errors are integer codes (`QQSLAM_OK` = 0) with static
//! messages (`qqslam_error_message`); nothing unwinds (`panic = "abort"`).
//!
//! Maps: `qqslam_map_bytes` / `qqslam_save_map` / `qqslam_load_map` write and
//! read the same checksummed `map.qqm` format as `qqslam run`.
//!
//! Tracking only (`qqslam_config.tracking_only = 1`): the handle holds the map,
//! the tracker and scratch, no mapper (`qqslam_required_bytes` is that much
//! smaller); load a map saved by a system of the same configuration, then push
//! frames: the first one is at the first pose, every later one is tracked
//! against the map, which is never changed.
#![cfg_attr(not(test), no_std)]
#![allow(non_camel_case_types)]
#![deny(missing_docs)]

use core::ffi::{c_char, c_int, c_void};
use core::mem::{align_of, size_of};
use core::ptr;
use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::encoding::{HashGridConfig, QueryConfig, SceneBound, TsdfMode};
use qqslam_core::glam::{Quat, Vec3};
use qqslam_core::persist::{self, PersistError};
use qqslam_core::render::SamplingConfig;
use qqslam_core::scene::{ChunkScratch, SceneConfig, SceneError, SceneModel};
use qqslam_core::slam::{
    BundleConfig, ConfigError, ConfigField, KeyframeStoreConfig, Localizer, SerialEvaluator,
    SlamConfig, SlamSystem, TrackingConfig,
};
use qqslam_core::tsdf::{TsdfConfig, TsdfStorage};
use qqslam_core::{Arena, ArenaPlan, Budget};

/// No code path is meant to reach this. If one does, stop the program at once
/// with an illegal-instruction trap (SIGILL on Unix) rather than spin: a hang
/// inside a C program's call is far harder to diagnose than a crash, and no
/// C library `abort` may exist on a bare-metal target.
#[cfg(not(any(test, feature = "host", feature = "panic-check")))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    trap()
}

/// The check build (`capi/check_no_panic.sh`): the handler calls a symbol no
/// library defines, so linking the archive with unused sections removed fails
/// exactly when a panic is reachable from an exported function.
#[cfg(all(not(any(test, feature = "host")), feature = "panic-check"))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    extern "C" {
        fn qqslam_capi_reachable_panic() -> !;
    }
    // SAFETY: never defined; this build is only linked to prove it unused.
    unsafe { qqslam_capi_reachable_panic() }
}

#[cfg(all(
    not(any(test, feature = "host")),
    any(target_arch = "x86", target_arch = "x86_64")
))]
#[cfg_attr(feature = "panic-check", allow(dead_code))]
fn trap() -> ! {
    // SAFETY: `ud2` is the architecture's defined undefined instruction: it
    // raises an invalid-opcode exception and never returns; it touches no
    // memory, stack or register the compiler relies on.
    unsafe { core::arch::asm!("ud2", options(noreturn, nomem, nostack)) }
}

#[cfg(all(not(any(test, feature = "host")), target_arch = "aarch64"))]
#[cfg_attr(feature = "panic-check", allow(dead_code))]
fn trap() -> ! {
    // SAFETY: `udf #0` is permanently undefined: it raises an exception and
    // never returns; it touches no memory, stack or register.
    unsafe { core::arch::asm!("udf #0", options(noreturn, nomem, nostack)) }
}

#[cfg(all(not(any(test, feature = "host")), target_arch = "arm"))]
#[cfg_attr(feature = "panic-check", allow(dead_code))]
fn trap() -> ! {
    // SAFETY: `udf #0` is permanently undefined in both ARM and Thumb state:
    // it raises an undefined-instruction exception and never returns.
    unsafe { core::arch::asm!("udf #0", options(noreturn, nomem, nostack)) }
}

#[cfg(all(not(any(test, feature = "host")), target_arch = "wasm32"))]
#[cfg_attr(feature = "panic-check", allow(dead_code))]
fn trap() -> ! {
    core::arch::wasm32::unreachable()
}

#[cfg(all(
    not(any(test, feature = "host")),
    not(any(
        target_arch = "x86",
        target_arch = "x86_64",
        target_arch = "aarch64",
        target_arch = "arm",
        target_arch = "wasm32"
    ))
))]
#[allow(clippy::empty_loop)]
#[cfg_attr(feature = "panic-check", allow(dead_code))]
fn trap() -> ! {
    // No trap instruction is known for this architecture: stop here.
    loop {}
}

/// The precompiled `core` carries unwind tables that name this symbol; with
/// `panic = "abort"` nothing ever unwinds, so it is never called. Defining it
/// lets C programs link the static library without `-Wl,--gc-sections`.
#[cfg(not(any(test, feature = "host")))]
#[no_mangle]
extern "C" fn rust_eh_personality() {}

/// Success.
pub const QQSLAM_OK: c_int = 0;
/// A required pointer argument is NULL.
pub const QQSLAM_ERR_NULL: c_int = 1;
/// The configuration is invalid (image size, intrinsics, bound, sizes or counts out of range).
pub const QQSLAM_ERR_CONFIG: c_int = 2;
/// The memory block is smaller than `qqslam_required_bytes` reports.
pub const QQSLAM_ERR_MEMORY: c_int = 3;
/// A buffer length does not match the configured image size or the point count.
pub const QQSLAM_ERR_SIZE: c_int = 4;
/// An argument value is invalid (misaligned pointer, depth scale, non-finite pose or point, bad handle).
pub const QQSLAM_ERR_ARGUMENT: c_int = 5;
/// The call is not valid now (pose before the first frame, first pose after it, u16 depth not
/// enabled, a tracking-only frame before a map is loaded).
pub const QQSLAM_ERR_STATE: c_int = 6;
/// The SLAM core failed while processing a frame or a query.
pub const QQSLAM_ERR_PROCESSING: c_int = 7;
/// A saved map was refused: truncated, corrupted (checksum), another format
/// version, or made with a different configuration. The map is left unchanged.
pub const QQSLAM_ERR_MAP: c_int = 8;

/// Every setting of a system. Fill it with `qqslam_config_default`, then adjust.
/// Flags are integers (0 = off). Units: pixels, metres.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct qqslam_config {
    /// Image width in pixels (every frame has this size).
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Scene bound, lower corner (world frame, metres).
    pub bound_min: [f32; 3],
    /// Scene bound, upper corner.
    pub bound_max: [f32; 3],
    /// Finest hash grid voxel, metres (finest resolution = largest extent / voxel).
    pub voxel: f32,
    /// Hash grid levels (2 features each; the codebook width is twice this).
    pub hash_levels: u32,
    /// log2 of the hash table size per level.
    pub hash_log2_table_size: u32,
    /// Resolution of the coarsest hash grid level (16; a small map wants about 4,
    /// so that its coarse levels fit the table without hashing).
    pub hash_base_resolution: u32,
    /// Codebook size (codes).
    pub codebook_size: u32,
    /// Feed and fuse the TSDF prior.
    pub tsdf_enabled: u32,
    /// TSDF vertices per axis (allocated even when disabled: keep it small then).
    pub tsdf_resolution: u32,
    /// TSDF truncation, voxels.
    pub tsdf_truncation_voxels: f32,
    /// Hidden width of the SDF network.
    pub sdf_hidden: u32,
    /// Hidden width of the colour network.
    pub color_hidden: u32,
    /// SDF truncation of the losses, metres (0.1).
    pub truncation: f32,
    /// Nearest sample depth, metres.
    pub near: f32,
    /// Farthest sample depth, metres.
    pub far: f32,
    /// Stratified samples per ray.
    pub stratified_samples: u32,
    /// Samples around the measured depth per ray.
    pub surface_samples: u32,
    /// Rays evaluated together (sizes the scratch memory).
    pub chunk_rays: u32,
    /// Tracking iterations per frame (1..=64).
    pub tracking_iterations: u32,
    /// Tracking rays per iteration.
    pub tracking_rays: u32,
    /// Pixels excluded at every border when sampling rays.
    pub border: u32,
    /// Mapping iterations on the first frame.
    pub init_iterations: u32,
    /// Rays per first-frame iteration.
    pub init_rays: u32,
    /// Mapping (bundle adjustment) iterations per keyframe.
    pub mapping_iterations: u32,
    /// Rays per mapping iteration.
    pub mapping_rays: u32,
    /// A keyframe (and bundle adjustment) every this many frames.
    pub keyframe_every: u32,
    /// Capacity of the keyframe ray store, rays.
    pub keyframe_capacity: u32,
    /// Keyframe slots (at least 2).
    pub max_keyframes: u32,
    /// Share of a keyframe's pixels kept as rays, (0, 1].
    pub keyframe_pixel_fraction: f32,
    /// Track only, against a map loaded with `qqslam_load_map` before the first
    /// frame (saved by a system of the same configuration, e.g. on a desktop):
    /// no mapping, so `qqslam_required_bytes` is the model, the tracker's rays
    /// and scratch only; the map is not changed. 0: full SLAM.
    pub tracking_only: u32,
    /// Reserve a `width * height` float buffer so `qqslam_push_frame_u16` can
    /// convert depth (0: only `qqslam_push_frame_f32`, which needs no buffer).
    pub depth_u16: u32,
    /// Seed of every random choice.
    pub seed: u64,
}

/// A camera-to-world pose (OpenCV camera axes: x right, y down, z forward).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct qqslam_pose {
    /// Rotation as a unit quaternion `x, y, z, w`.
    pub rotation: [f32; 4],
    /// Camera centre in world coordinates, metres.
    pub translation: [f32; 3],
}

/// What happened to one frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct qqslam_frame_info {
    /// Frame number, 0 for the first.
    pub index: u32,
    /// Keyframe slot this frame became, or -1.
    pub keyframe: i32,
    /// 1 if tracking diverged and the constant-velocity guess was kept.
    pub fell_back: i32,
    /// Lowest tracking loss (NaN for the first frame).
    pub tracking_loss: f32,
}

const MAGIC: u64 = 0x7171_736C_616D_0001;

/// Points staged per call of the core's query (stack memory: 7 floats each).
const QUERY_BLOCK: usize = 64;

/// The opaque system handle: lives inside the caller's memory block; use it from
/// one thread at a time.
pub struct qqslam {
    magic: u64,
    // The arena slices borrow the caller's block, which the contract of
    // `qqslam_create` keeps alive and unmoved for as long as the handle is used.
    engine: Engine,
    staging: &'static mut [f32],
    k: Intrinsics,
    first_pose: Option<Pose>,
    pose: Option<Pose>,
    last_error: c_int,
}

/// What a handle runs: full SLAM, or tracking against a loaded map.
// One per handle, in the caller's block; there is no heap to box the larger variant into.
#[allow(clippy::large_enum_variant)]
enum Engine {
    Slam {
        slam: SlamSystem<'static>,
        eval: SerialEvaluator<'static>,
    },
    Tracking {
        localizer: Localizer<'static>,
        map_loaded: bool,
    },
}

/// One processed frame, whichever engine ran it.
struct Processed {
    index: u32,
    pose: Pose,
    keyframe: Option<usize>,
    fell_back: bool,
    tracking_loss: f32,
}

impl Engine {
    fn frames(&self) -> u32 {
        match self {
            Self::Slam { slam, .. } => slam.frames(),
            Self::Tracking { localizer, .. } => localizer.frames(),
        }
    }

    fn set_frame_interval(&mut self, seconds: f32) {
        match self {
            Self::Slam { slam, .. } => slam.set_frame_interval(seconds),
            Self::Tracking { localizer, .. } => localizer.set_frame_interval(seconds),
        }
    }

    fn model(&self) -> &SceneModel<'static> {
        match self {
            Self::Slam { slam, .. } => slam.model(),
            Self::Tracking { localizer, .. } => localizer.model(),
        }
    }

    fn model_and_scratch(&mut self) -> (&SceneModel<'static>, &mut ChunkScratch<'static>) {
        match self {
            Self::Slam { slam, eval } => (slam.model(), eval.scratch()),
            Self::Tracking { localizer, .. } => localizer.model_and_scratch(),
        }
    }

    fn load_map(&mut self, data: &[u8]) -> Result<(), PersistError> {
        match self {
            Self::Slam { slam, .. } => persist::restore(data, slam.model_mut()),
            Self::Tracking {
                localizer,
                map_loaded,
                ..
            } => {
                localizer.load_map(data)?;
                *map_loaded = true;
                Ok(())
            }
        }
    }

    fn process(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        first_pose: Option<Pose>,
    ) -> Result<Processed, c_int> {
        match self {
            Self::Slam { slam, eval } => {
                let r = slam
                    .process_frame(frame, k, first_pose, eval)
                    .map_err(processing)?;
                Ok(Processed {
                    index: r.index,
                    pose: r.pose,
                    keyframe: r.keyframe,
                    fell_back: r.fell_back,
                    tracking_loss: r.tracking.map_or(f32::NAN, |t| t.best_loss as f32),
                })
            }
            Self::Tracking {
                localizer,
                map_loaded,
            } => {
                if !*map_loaded {
                    return Err(QQSLAM_ERR_STATE);
                }
                let index = localizer.frames();
                let (pose, fell_back, tracking_loss) = if index == 0 {
                    // The first frame is where tracking starts: its pose is given.
                    let pose = first_pose.unwrap_or(Pose::IDENTITY);
                    localizer.start(pose).map_err(processing)?;
                    (pose, false, f32::NAN)
                } else {
                    let t = localizer.track(frame, k).map_err(processing)?;
                    (t.pose, t.fell_back, t.tracking.best_loss as f32)
                };
                Ok(Processed {
                    index,
                    pose,
                    keyframe: None,
                    fell_back,
                    tracking_loss,
                })
            }
        }
    }
}

/// A validated configuration and its memory layout.
struct Layout {
    slam: SlamConfig,
    k: Intrinsics,
    staging: usize,
    tracking_only: bool,
    arena: ArenaPlan,
}

/// The first field of a `qqslam_config` that makes it invalid.
#[derive(Clone, Copy, Debug, PartialEq)]
enum ConfigFault {
    /// A C field of its own (image size, intrinsics, voxel).
    Field(&'static core::ffi::CStr),
    /// A rule of the core ([`SlamConfig::validate`]).
    Core(ConfigError),
    /// The sizes add up to more than the address space.
    TooLarge,
}

impl Layout {
    fn new(c: &qqslam_config) -> Result<Self, ConfigFault> {
        let k = Intrinsics::new(c.fx, c.fy, c.cx, c.cy, c.width, c.height)
            .map_err(|_| ConfigFault::Field(intrinsics_field(c)))?;
        let pixels = (c.width as usize)
            .checked_mul(c.height as usize)
            .ok_or(ConfigFault::TooLarge)?;
        let slam = slam_config(c)?;
        slam.validate().map_err(ConfigFault::Core)?;
        let staging = if c.depth_u16 != 0 { pixels } else { 0 };
        let tracking_only = c.tracking_only != 0;
        let plan = if tracking_only {
            Localizer::plan(&slam)
        } else {
            Budget::plan(&slam)
        };
        let arena = plan
            .map_err(|e| ConfigFault::Core(ConfigError::Scene(e)))?
            .with::<f32>(staging);
        if arena.bytes() == usize::MAX {
            return Err(ConfigFault::TooLarge);
        }
        Ok(Self {
            slam,
            k,
            staging,
            tracking_only,
            arena,
        })
    }

    /// Handle, its worst-case alignment padding and the arena.
    fn bytes(&self) -> Option<usize> {
        size_of::<qqslam>()
            .checked_add(align_of::<qqslam>() - 1)?
            .checked_add(self.arena.bytes())
    }
}

/// Which intrinsics field `Intrinsics::new` refused (the first that is wrong).
fn intrinsics_field(c: &qqslam_config) -> &'static core::ffi::CStr {
    let focal = |f: f32| f.is_finite() && f > 0.0;
    if c.width == 0 {
        c"width"
    } else if c.height == 0 {
        c"height"
    } else if !focal(c.fx) {
        c"fx"
    } else if !focal(c.fy) {
        c"fy"
    } else if !c.cx.is_finite() {
        c"cx"
    } else {
        c"cy"
    }
}

/// The core configuration of a C configuration, not yet validated (the
/// runtime's mapping; the same seeds).
fn slam_config(c: &qqslam_config) -> Result<SlamConfig, ConfigFault> {
    let bound = SceneBound::new(c.bound_min, c.bound_max);
    bound
        .validate()
        .map_err(|_| ConfigFault::Field(c"bound_min"))?;
    let finest = bound.max_extent() / c.voxel;
    if !(c.voxel.is_finite() && c.voxel > 0.0 && finest.is_finite()) {
        return Err(ConfigFault::Field(c"voxel"));
    }
    let mut query = QueryConfig::for_bound(bound, c.voxel);
    query.grid = HashGridConfig::with_finest(
        c.hash_levels,
        c.hash_log2_table_size,
        c.hash_base_resolution,
        finest,
    );
    query.codebook.codes = c.codebook_size;
    query.codebook.dim = c
        .hash_levels
        .checked_mul(2)
        .ok_or(ConfigFault::Field(c"hash_levels"))?;
    query.tsdf = if c.tsdf_enabled != 0 {
        TsdfMode::Quantized
    } else {
        TsdfMode::Off
    };
    query.tsdf_volume = TsdfConfig {
        resolution: c.tsdf_resolution,
        truncation_voxels: c.tsdf_truncation_voxels,
        storage: TsdfStorage::Fixed,
        ..TsdfConfig::default()
    };
    let scene = SceneConfig {
        query,
        sampling: SamplingConfig {
            stratified: c.stratified_samples as usize,
            surface: c.surface_samples as usize,
            near: c.near,
            far: c.far,
            ..SamplingConfig::default()
        },
        sdf_hidden: c.sdf_hidden as usize,
        rgb_hidden: c.color_hidden as usize,
        chunk_rays: c.chunk_rays as usize,
        truncation: c.truncation,
        ..SceneConfig::default()
    };
    Ok(SlamConfig {
        scene,
        tracking: TrackingConfig {
            iterations: c.tracking_iterations as usize,
            rays: c.tracking_rays as usize,
            border: c.border,
            ..TrackingConfig::default()
        },
        bundle: BundleConfig {
            iterations: c.mapping_iterations as usize,
            rays: c.mapping_rays.max(c.init_rays) as usize,
            border: c.border,
            ..BundleConfig::default()
        },
        keyframes: KeyframeStoreConfig {
            max_rays: c.keyframe_capacity as usize,
            max_keyframes: c.max_keyframes as usize,
            pixel_fraction: c.keyframe_pixel_fraction,
        },
        keyframe_every: c.keyframe_every,
        init_iterations: c.init_iterations as usize,
        init_rays: c.init_rays as usize,
        fuse_tsdf: c.tsdf_enabled != 0,
        ..SlamConfig::default()
    }
    .with_seed(c.seed))
}

/// The `qqslam_config` field that sets a core field (for fields the C ABI
/// fixes: the core's own path).
fn c_field(field: ConfigField) -> &'static core::ffi::CStr {
    use ConfigField as F;
    match field {
        F::Bound => c"bound_min",
        F::HashLevels | F::CodebookDim => c"hash_levels",
        F::HashLog2TableSize => c"hash_log2_table_size",
        F::HashBaseResolution => c"hash_base_resolution",
        F::Truncation => c"truncation",
        F::HashPerLevelScale => c"voxel",
        F::CodebookCodes => c"codebook_size",
        F::TsdfResolution => c"tsdf_resolution",
        F::TsdfTruncationVoxels => c"tsdf_truncation_voxels",
        F::StratifiedSamples => c"stratified_samples",
        F::SurfaceSamples => c"surface_samples",
        F::Near => c"near",
        F::Far => c"far",
        F::SdfHidden => c"sdf_hidden",
        F::RgbHidden => c"color_hidden",
        F::ChunkRays => c"chunk_rays",
        F::TrackingIterations => c"tracking_iterations",
        F::TrackingWarmupIterations => c"tracking_iterations",
        F::TrackingRays => c"tracking_rays",
        F::BundleRays => c"mapping_rays",
        F::KeyframeMaxRays => c"keyframe_capacity",
        F::MaxKeyframes => c"max_keyframes",
        F::KeyframePixelFraction => c"keyframe_pixel_fraction",
        F::KeyframeEvery => c"keyframe_every",
        F::InitRays => c"init_rays",
        F::CoordResolution
        | F::OneblobBins
        | F::HashInitRange
        | F::CodebookLambda
        | F::TsdfEmptyValue
        | F::SurfaceRange
        | F::DepthMargin
        | F::LossWeight
        | F::GeoFeatures
        | F::TrackingLrRotation
        | F::TrackingLrTranslation
        | F::TrackingAdamMoments
        | F::TrackingConvergedRgb
        | F::TrackingMinValidDepth
        | F::TrackingLrFinalRatio
        | F::TrackingReferenceInterval
        | F::TrackingMaxLrScale
        | F::TrackingStopTolerance
        | F::TrackingStratifiedSamples
        | F::TrackingDepthMargin
        | F::BundleLrPose
        | F::BundleAdamMoments
        | F::RatesGrid
        | F::RatesNetworks
        | F::RatesCodes
        | F::DivergenceRatio => c"(a setting the C ABI fixes)",
    }
}

fn default_config() -> qqslam_config {
    let s = SlamConfig::default();
    let q = QueryConfig::default();
    let b = SceneBound::default();
    qqslam_config {
        // TUM fr1 at full resolution.
        width: 640,
        height: 480,
        fx: 517.3,
        fy: 516.5,
        cx: 318.6,
        cy: 255.3,
        bound_min: b.min,
        bound_max: b.max,
        voxel: QueryConfig::DEFAULT_VOXEL,
        hash_levels: q.grid.levels,
        hash_log2_table_size: q.grid.log2_table_size,
        hash_base_resolution: q.grid.base_resolution,
        codebook_size: q.codebook.codes,
        tsdf_enabled: 1,
        tsdf_resolution: q.tsdf_volume.resolution,
        tsdf_truncation_voxels: q.tsdf_volume.truncation_voxels,
        sdf_hidden: s.scene.sdf_hidden as u32,
        color_hidden: s.scene.rgb_hidden as u32,
        truncation: s.scene.truncation,
        near: s.scene.sampling.near,
        far: s.scene.sampling.far,
        stratified_samples: s.scene.sampling.stratified as u32,
        surface_samples: s.scene.sampling.surface as u32,
        chunk_rays: s.scene.chunk_rays as u32,
        tracking_iterations: s.tracking.iterations as u32,
        tracking_rays: s.tracking.rays as u32,
        border: s.tracking.border,
        init_iterations: s.init_iterations as u32,
        init_rays: s.bundle.rays as u32,
        mapping_iterations: s.bundle.iterations as u32,
        mapping_rays: s.bundle.rays as u32,
        keyframe_every: s.keyframe_every,
        keyframe_capacity: KeyframeStoreConfig::DESKTOP.max_rays as u32,
        max_keyframes: KeyframeStoreConfig::DESKTOP.max_keyframes as u32,
        keyframe_pixel_fraction: s.keyframes.pixel_fraction,
        tracking_only: 0,
        depth_u16: 1,
        seed: s.seed,
    }
}

fn aligned<T>(p: *const T) -> bool {
    (p as usize).is_multiple_of(align_of::<T>())
}

/// A checked, non-empty borrowed array of `len` elements (`len > 0`).
///
/// # Safety
/// `p`, when non-NULL and aligned, must point to `len` readable elements that
/// stay valid and unmodified for `'b`.
unsafe fn input<'b, T>(p: *const T, len: usize) -> Result<&'b [T], c_int> {
    if p.is_null() {
        return Err(QQSLAM_ERR_NULL);
    }
    if !aligned(p) {
        return Err(QQSLAM_ERR_ARGUMENT);
    }
    // SAFETY: non-NULL and aligned (checked); validity for `len` elements is the
    // caller's contract, stated on every exported function.
    Ok(unsafe { core::slice::from_raw_parts(p, len) })
}

/// A checked mutable array of `len` elements.
///
/// # Safety
/// As [`input`], writable and not aliased.
unsafe fn output<'b, T>(p: *mut T, len: usize) -> Result<&'b mut [T], c_int> {
    if p.is_null() {
        return Err(QQSLAM_ERR_NULL);
    }
    if !aligned(p) {
        return Err(QQSLAM_ERR_ARGUMENT);
    }
    // SAFETY: as in `input`; exclusivity is the caller's contract.
    Ok(unsafe { core::slice::from_raw_parts_mut(p, len) })
}

/// The handle behind `h`, after the checks a pointer allows.
///
/// # Safety
/// `h` must be NULL or a handle from `qqslam_create` whose memory is still alive.
unsafe fn handle<'h>(h: *mut qqslam) -> Result<&'h mut qqslam, c_int> {
    if h.is_null() {
        return Err(QQSLAM_ERR_NULL);
    }
    if !aligned(h) {
        return Err(QQSLAM_ERR_ARGUMENT);
    }
    // SAFETY: non-NULL, aligned, and by contract inside a live block; the magic
    // is read through a raw pointer before any reference is formed.
    let magic = unsafe { ptr::addr_of!((*h).magic).read() };
    if magic != MAGIC {
        return Err(QQSLAM_ERR_ARGUMENT);
    }
    // SAFETY: a live handle written by `qqslam_create`; the caller does not use
    // it from two threads at once (documented in the header).
    Ok(unsafe { &mut *h })
}

/// Runs `f` on the handle, recording a failure as its last error.
///
/// # Safety
/// As [`handle`].
unsafe fn with_handle(h: *mut qqslam, f: impl FnOnce(&mut qqslam) -> Result<(), c_int>) -> c_int {
    // SAFETY: forwarded contract.
    match unsafe { handle(h) } {
        Err(e) => e,
        Ok(s) => match f(s) {
            Ok(()) => QQSLAM_OK,
            Err(e) => {
                s.last_error = e;
                e
            }
        },
    }
}

fn processing(e: SceneError) -> c_int {
    match e {
        SceneError::Shape(_) => QQSLAM_ERR_SIZE,
        _ => QQSLAM_ERR_PROCESSING,
    }
}

fn pose_from_c(p: &qqslam_pose) -> Result<Pose, c_int> {
    let [x, y, z, w] = p.rotation;
    let q = Quat::from_xyzw(x, y, z, w);
    let t = Vec3::from_array(p.translation);
    if !(q.is_finite() && t.is_finite()) || q.length_squared() < 1e-12 {
        return Err(QQSLAM_ERR_ARGUMENT);
    }
    Ok(Pose::from_quat_translation(q, t))
}

/// Fills `cfg` with the defaults (METHOD.md's settings; TUM fr1 640x480 intrinsics,
/// a 12 m cube bound). Returns `QQSLAM_OK` or `QQSLAM_ERR_NULL`.
///
/// # Safety
/// `cfg` must be NULL or point to a writable `qqslam_config`.
#[no_mangle]
pub unsafe extern "C" fn qqslam_config_default(cfg: *mut qqslam_config) -> c_int {
    if cfg.is_null() {
        return QQSLAM_ERR_NULL;
    }
    // SAFETY: non-NULL; unaligned writes are allowed.
    unsafe { cfg.write_unaligned(default_config()) };
    QQSLAM_OK
}

/// Bytes of memory `qqslam_create` needs for `cfg` (any alignment), or 0 when
/// `cfg` is NULL or invalid (`qqslam_create` then says why).
///
/// # Safety
/// `cfg` must be NULL or point to a readable `qqslam_config`.
#[no_mangle]
pub unsafe extern "C" fn qqslam_required_bytes(cfg: *const qqslam_config) -> usize {
    if cfg.is_null() {
        return 0;
    }
    // SAFETY: non-NULL; unaligned reads are allowed.
    let c = unsafe { cfg.read_unaligned() };
    Layout::new(&c).ok().and_then(|l| l.bytes()).unwrap_or(0)
}

/// The name of the first field of `cfg` that makes it invalid, as a static
/// NUL-terminated string (`"tracking_iterations"`), or NULL when `cfg` is valid
/// (or NULL). `"(a setting the C ABI fixes)"` means no field of
/// `qqslam_config` sets the core setting at fault, `"(the settings together)"`
/// that each field is in range but the model cannot be built from them, and
/// `"sizes"` that the memory they need overflows.
///
/// # Safety
/// `cfg` must be NULL or point to a readable `qqslam_config`.
#[no_mangle]
pub unsafe extern "C" fn qqslam_config_invalid_field(cfg: *const qqslam_config) -> *const c_char {
    if cfg.is_null() {
        return ptr::null();
    }
    // SAFETY: non-NULL; unaligned reads are allowed.
    let c = unsafe { cfg.read_unaligned() };
    let name = match Layout::new(&c) {
        Ok(l) if l.bytes().is_some() => return ptr::null(),
        Ok(_) | Err(ConfigFault::TooLarge) => c"sizes",
        Err(ConfigFault::Field(f)) => f,
        Err(ConfigFault::Core(e)) => e.field().map_or(c"(the settings together)", c_field),
    };
    name.as_ptr()
}

/// Creates a system inside `mem` (`len` bytes, at least `qqslam_required_bytes`)
/// and stores its handle in `*out` (NULL on failure). The handle lives in `mem`:
/// keep the block alive and unmoved while using it, free it to discard it.
///
/// # Safety
/// `cfg` must be NULL or readable; `mem` NULL or valid for `len` writable bytes
/// that nothing else uses while the handle exists; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn qqslam_create(
    cfg: *const qqslam_config,
    mem: *mut c_void,
    len: usize,
    out: *mut *mut qqslam,
) -> c_int {
    if out.is_null() {
        return QQSLAM_ERR_NULL;
    }
    // SAFETY: non-NULL; unaligned writes are allowed.
    unsafe { out.write_unaligned(ptr::null_mut()) };
    if cfg.is_null() || mem.is_null() {
        return QQSLAM_ERR_NULL;
    }
    // SAFETY: non-NULL; unaligned reads are allowed.
    let c = unsafe { cfg.read_unaligned() };
    let Ok(layout) = Layout::new(&c) else {
        return QQSLAM_ERR_CONFIG;
    };
    let Some(needed) = layout.bytes() else {
        return QQSLAM_ERR_CONFIG;
    };
    if len < needed {
        return QQSLAM_ERR_MEMORY;
    }
    let base = mem.cast::<u8>();
    let pad = base.align_offset(align_of::<qqslam>());
    if pad >= align_of::<qqslam>() {
        return QQSLAM_ERR_MEMORY;
    }
    let head = pad + size_of::<qqslam>();
    // SAFETY: `head <= needed <= len`, so both pointers stay inside the block.
    let (slot, rest) = unsafe { (base.add(pad).cast::<qqslam>(), base.add(head)) };
    // SAFETY: the block's bytes after the handle, valid and exclusive for as
    // long as the handle is used (the caller's contract); `'static` stands for
    // that lifetime, which Rust cannot name across the C boundary.
    let bytes: &'static mut [u8] = unsafe { core::slice::from_raw_parts_mut(rest, len - head) };
    let mut arena = Arena::new(bytes);
    let engine = if layout.tracking_only {
        Localizer::new(layout.slam, &mut arena).map(|localizer| Engine::Tracking {
            localizer,
            map_loaded: false,
        })
    } else {
        SlamSystem::new(layout.slam, &mut arena).and_then(|slam| {
            let eval = SerialEvaluator::new(&layout.slam.scene, &mut arena)?;
            Ok(Engine::Slam { slam, eval })
        })
    };
    let built = engine.and_then(|engine| Ok((engine, arena.alloc::<f32>(layout.staging)?)));
    let (engine, staging) = match built {
        Ok(parts) => parts,
        Err(SceneError::Arena(_)) => return QQSLAM_ERR_MEMORY,
        Err(_) => return QQSLAM_ERR_CONFIG,
    };
    // SAFETY: `slot` is aligned and inside the block, before the arena bytes.
    unsafe {
        slot.write(qqslam {
            magic: MAGIC,
            engine,
            staging,
            k: layout.k,
            first_pose: None,
            pose: None,
            last_error: QQSLAM_OK,
        });
        out.write_unaligned(slot);
    }
    QQSLAM_OK
}

/// Sets the pose of the first frame (identity otherwise, e.g. ground truth for
/// evaluation). Only before the first frame (`QQSLAM_ERR_STATE` after it).
///
/// # Safety
/// `h` must be NULL or a live handle; `pose` NULL or readable.
#[no_mangle]
pub unsafe extern "C" fn qqslam_set_first_pose(h: *mut qqslam, pose: *const qqslam_pose) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            if pose.is_null() {
                return Err(QQSLAM_ERR_NULL);
            }
            if s.engine.frames() > 0 {
                return Err(QQSLAM_ERR_STATE);
            }
            // SAFETY: non-NULL; unaligned reads are allowed.
            let p = pose.read_unaligned();
            s.first_pose = Some(pose_from_c(&p)?);
            Ok(())
        })
    }
}

/// Sets the time in seconds between the next frame and the one before it (from
/// the camera's timestamps). The next frame's tracking then scales its learning
/// rates by `(seconds * 30)^2` and its iterations by `seconds * 30` (the
/// configuration is set for 30 Hz; intervals within 10% of 1/30 s change
/// nothing), so a camera at another rate, or a dropped frame, tracks as well as
/// 30 Hz input. It holds for one frame; without it the configured rates are used.
/// `QQSLAM_ERR_ARGUMENT` for a value that is not finite and above 0.
///
/// # Safety
/// `h` must be NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn qqslam_set_frame_interval(h: *mut qqslam, seconds: f32) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            if !(seconds.is_finite() && seconds > 0.0) {
                return Err(QQSLAM_ERR_ARGUMENT);
            }
            s.engine.set_frame_interval(seconds);
            Ok(())
        })
    }
}

impl qqslam {
    fn push(
        &mut self,
        rgb: &[u8],
        depth: Option<&[f32]>,
        info: *mut qqslam_frame_info,
    ) -> Result<(), c_int> {
        let (w, h) = (self.k.width, self.k.height);
        let rgb = RgbView::new(w, h, rgb).map_err(|_| QQSLAM_ERR_SIZE)?;
        let depth =
            DepthView::new(w, h, depth.unwrap_or(self.staging)).map_err(|_| QQSLAM_ERR_SIZE)?;
        let frame = FrameView::new(rgb, depth).map_err(|_| QQSLAM_ERR_SIZE)?;
        let r = self.engine.process(&frame, &self.k, self.first_pose)?;
        self.pose = Some(r.pose);
        if !info.is_null() {
            let i = qqslam_frame_info {
                index: r.index,
                keyframe: r.keyframe.and_then(|k| i32::try_from(k).ok()).unwrap_or(-1),
                fell_back: i32::from(r.fell_back),
                tracking_loss: r.tracking_loss,
            };
            // SAFETY: non-NULL; unaligned writes are allowed.
            unsafe { info.write_unaligned(i) };
        }
        Ok(())
    }

    fn pixels(&self) -> usize {
        self.k.pixel_count()
    }
}

/// Tracks and maps one frame: `rgb` is `3 * width * height` bytes (RGB, row-major),
/// `depth` `width * height` raw values, metres = raw / `depth_scale` (0 = invalid;
/// e.g. 5000 for TUM, 1000 for millimetres). Needs `depth_u16 = 1` in the
/// configuration. `info` may be NULL.
///
/// # Safety
/// `h` NULL or a live handle; `rgb`/`depth` NULL or readable for their lengths;
/// `info` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn qqslam_push_frame_u16(
    h: *mut qqslam,
    rgb: *const u8,
    rgb_len: usize,
    depth: *const u16,
    depth_len: usize,
    depth_scale: f32,
    info: *mut qqslam_frame_info,
) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            // SAFETY: caller's contract on `rgb` and `depth`.
            let (rgb, depth) = (input(rgb, rgb_len)?, input(depth, depth_len)?);
            if !(depth_scale.is_finite() && depth_scale > 0.0) {
                return Err(QQSLAM_ERR_ARGUMENT);
            }
            if s.staging.is_empty() {
                return Err(QQSLAM_ERR_STATE);
            }
            if rgb_len != 3 * s.pixels() || depth_len != s.pixels() {
                return Err(QQSLAM_ERR_SIZE);
            }
            let inv = 1.0 / depth_scale;
            for (m, &raw) in s.staging.iter_mut().zip(depth) {
                *m = f32::from(raw) * inv;
            }
            s.push(rgb, None, info)
        })
    }
}

/// As `qqslam_push_frame_u16` with depth in metres as floats (0, negative or
/// non-finite = invalid); needs no conversion buffer.
///
/// # Safety
/// As `qqslam_push_frame_u16`.
#[no_mangle]
pub unsafe extern "C" fn qqslam_push_frame_f32(
    h: *mut qqslam,
    rgb: *const u8,
    rgb_len: usize,
    depth: *const f32,
    depth_len: usize,
    info: *mut qqslam_frame_info,
) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            // SAFETY: caller's contract on `rgb` and `depth`.
            let (rgb, depth) = (input(rgb, rgb_len)?, input(depth, depth_len)?);
            if rgb_len != 3 * s.pixels() || depth_len != s.pixels() {
                return Err(QQSLAM_ERR_SIZE);
            }
            s.push(rgb, Some(depth), info)
        })
    }
}

/// The current (latest frame's) camera-to-world pose.
///
/// # Safety
/// `h` NULL or a live handle; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn qqslam_get_pose(h: *mut qqslam, out: *mut qqslam_pose) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            if out.is_null() {
                return Err(QQSLAM_ERR_NULL);
            }
            let p = s.pose.ok_or(QQSLAM_ERR_STATE)?;
            let c = qqslam_pose {
                rotation: p.quat().to_array(),
                translation: p.translation.to_array(),
            };
            // SAFETY: non-NULL; unaligned writes are allowed.
            out.write_unaligned(c);
            Ok(())
        })
    }
}

/// The current camera-to-world pose as a row-major 4x4 matrix (`len` must be 16).
///
/// # Safety
/// `h` NULL or a live handle; `out` NULL or writable for `len` floats.
#[no_mangle]
pub unsafe extern "C" fn qqslam_get_pose_matrix(
    h: *mut qqslam,
    out: *mut f32,
    len: usize,
) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            // SAFETY: caller's contract on `out`.
            let out = output(out, len)?;
            if len != 16 {
                return Err(QQSLAM_ERR_SIZE);
            }
            let p = s.pose.ok_or(QQSLAM_ERR_STATE)?;
            // glam is column-major: the transpose's columns are the rows.
            out.copy_from_slice(&p.to_mat4().transpose().to_cols_array());
            Ok(())
        })
    }
}

/// SDF (in units of the configured `truncation`; > 0 outside surfaces) and, if `rgb` is
/// not NULL, colour in [0, 1] at `n` world points. `points` holds `3 * n` floats
/// (x, y, z per point), `sdf` `n`, `rgb` `3 * n` (r, g, b per point). `n = 0` is
/// a no-op (pointers may then be NULL).
///
/// # Safety
/// `h` NULL or a live handle; the arrays NULL or valid for their lengths.
#[no_mangle]
pub unsafe extern "C" fn qqslam_query(
    h: *mut qqslam,
    points: *const f32,
    n: usize,
    sdf: *mut f32,
    rgb: *mut f32,
) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            if n == 0 {
                return Ok(());
            }
            let n3 = n.checked_mul(3).ok_or(QQSLAM_ERR_SIZE)?;
            // SAFETY: caller's contract on the arrays.
            let (points, sdf) = (input(points, n3)?, output(sdf, n)?);
            let rgb = if rgb.is_null() {
                None
            } else {
                // SAFETY: caller's contract on `rgb`.
                Some(output(rgb, n3)?)
            };
            if !points.iter().all(|v| v.is_finite()) {
                return Err(QQSLAM_ERR_ARGUMENT);
            }
            s.query(points, sdf, rgb)
        })
    }
}

impl qqslam {
    fn query(
        &mut self,
        points: &[f32],
        sdf: &mut [f32],
        mut rgb: Option<&mut [f32]>,
    ) -> Result<(), c_int> {
        let block = QUERY_BLOCK
            .min(self.engine.model().config().chunk_points())
            .max(1);
        let mut soa = [0.0f32; 3 * QUERY_BLOCK];
        let mut s_out = [0.0f32; QUERY_BLOCK];
        let mut c_out = [0.0f32; 3 * QUERY_BLOCK];
        for (b, (pts, sd)) in points
            .chunks(3 * block)
            .zip(sdf.chunks_mut(block))
            .enumerate()
        {
            let m = sd.len();
            // Checked slicing (`m <= block <= QUERY_BLOCK` by the chunking) keeps
            // the C library free of panic paths.
            let soa = soa.get_mut(..3 * m).ok_or(QQSLAM_ERR_SIZE)?;
            let (xs, yz) = soa.split_at_mut_checked(m).ok_or(QQSLAM_ERR_SIZE)?;
            let (ys, zs) = yz.split_at_mut_checked(m).ok_or(QQSLAM_ERR_SIZE)?;
            for (((x, y), z), p) in xs
                .iter_mut()
                .zip(ys.iter_mut())
                .zip(zs.iter_mut())
                .zip(pts.chunks_exact(3))
            {
                if let [px, py, pz] = *p {
                    (*x, *y, *z) = (px, py, pz);
                }
            }
            let colour = c_out.get_mut(..3 * m).ok_or(QQSLAM_ERR_SIZE)?;
            let s_out = s_out.get_mut(..m).ok_or(QQSLAM_ERR_SIZE)?;
            let want_rgb = rgb.is_some();
            let (model, scratch) = self.engine.model_and_scratch();
            model
                .query(soa, m, scratch, s_out, want_rgb.then_some(&mut *colour))
                .map_err(processing)?;
            for (dst, &src) in sd.iter_mut().zip(s_out.iter()) {
                *dst = src;
            }
            if let Some(out) = rgb.as_deref_mut() {
                let dst = out.get_mut(3 * b * block..3 * (b * block + m));
                let (rs, gb) = colour.split_at_checked(m).ok_or(QQSLAM_ERR_SIZE)?;
                let (gs, bs) = gb.split_at_checked(m).ok_or(QQSLAM_ERR_SIZE)?;
                for (px, ((r, g), b)) in dst
                    .into_iter()
                    .flat_map(|d| d.chunks_exact_mut(3))
                    .zip(rs.iter().zip(gs).zip(bs))
                {
                    if let [pr, pg, pb] = px {
                        (*pr, *pg, *pb) = (*r, *g, *b);
                    }
                }
            }
        }
        Ok(())
    }
}

fn map_error(e: PersistError) -> c_int {
    match e {
        PersistError::BufferTooSmall { .. } => QQSLAM_ERR_SIZE,
        _ => QQSLAM_ERR_MAP,
    }
}

/// Bytes `qqslam_save_map` writes for the current map (networks, hash grid,
/// codebook, TSDF), or 0 for a NULL or invalid handle. The TSDF is run-length
/// coded, so this changes as frames are fused: ask right before saving.
///
/// # Safety
/// `h` NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn qqslam_map_bytes(h: *const qqslam) -> usize {
    // SAFETY: forwarded contract (read only).
    match unsafe { handle(h.cast_mut()) } {
        Ok(s) => persist::serialized_len(s.engine.model(), None),
        Err(_) => 0,
    }
}

/// Serialises the map into `buf` (`len` bytes, at least `qqslam_map_bytes`):
/// versioned, checksummed, little-endian, independent of the host. Writes the
/// byte count to `written` when it is not NULL. `QQSLAM_ERR_SIZE` when `buf` is
/// too small (nothing is written then).
///
/// # Safety
/// `h` NULL or a live handle; `buf` NULL or writable for `len` bytes; `written`
/// NULL or a writable `size_t`.
#[no_mangle]
pub unsafe extern "C" fn qqslam_save_map(
    h: *mut qqslam,
    buf: *mut u8,
    len: usize,
    written: *mut usize,
) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            if !written.is_null() && !aligned(written) {
                return Err(QQSLAM_ERR_ARGUMENT);
            }
            // SAFETY: caller's contract on `buf`.
            let out = output(buf, len)?;
            let n = persist::serialize(s.engine.model(), None, out).map_err(map_error)?;
            if !written.is_null() {
                // SAFETY: non-NULL and aligned (checked); writable by contract.
                written.write(n);
            }
            Ok(())
        })
    }
}

/// Replaces the map with one saved by `qqslam_save_map` from a system with the
/// same configuration. The whole buffer (length, version, checksum,
/// configuration fingerprint, every section) is checked before anything is
/// written: on `QQSLAM_ERR_MAP` the current map is unchanged. The trajectory
/// state (frame count, last poses) is kept.
///
/// # Safety
/// `h` NULL or a live handle; `buf` NULL or readable for `len` bytes.
#[no_mangle]
pub unsafe extern "C" fn qqslam_load_map(h: *mut qqslam, buf: *const u8, len: usize) -> c_int {
    // SAFETY: forwarded contract.
    unsafe {
        with_handle(h, |s| {
            // SAFETY: caller's contract on `buf`.
            let data = input(buf, len)?;
            s.engine.load_map(data).map_err(map_error)
        })
    }
}

/// The code of the most recent failed call on `h` (`QQSLAM_OK` if none), or
/// `QQSLAM_ERR_NULL` / `QQSLAM_ERR_ARGUMENT` for a NULL or invalid handle.
///
/// # Safety
/// `h` NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn qqslam_last_error(h: *const qqslam) -> c_int {
    // SAFETY: forwarded contract (read only).
    match unsafe { handle(h.cast_mut()) } {
        Ok(s) => s.last_error,
        Err(e) => e,
    }
}

/// A static, NUL-terminated English message for an error code (never NULL).
#[no_mangle]
pub extern "C" fn qqslam_error_message(code: c_int) -> *const c_char {
    let m: &'static core::ffi::CStr = match code {
        QQSLAM_OK => c"success",
        QQSLAM_ERR_NULL => c"a required pointer argument is NULL",
        QQSLAM_ERR_CONFIG => c"invalid configuration (image size, intrinsics, bound, sizes or counts out of range)",
        QQSLAM_ERR_MEMORY => c"memory block smaller than qqslam_required_bytes",
        QQSLAM_ERR_SIZE => c"buffer length does not match the configured image size or point count",
        QQSLAM_ERR_ARGUMENT => c"invalid argument (misaligned pointer, depth scale, non-finite pose or point, or not a qqslam handle)",
        QQSLAM_ERR_STATE => c"call not valid now (no frame yet, first pose after the first frame, u16 depth not enabled, or tracking only without a loaded map)",
        QQSLAM_ERR_PROCESSING => c"the SLAM core failed on this frame or query",
        QQSLAM_ERR_MAP => c"saved map refused (truncated, corrupted, other version or configuration); map unchanged",
        _ => c"unknown qqslam error code",
    };
    m.as_ptr()
}

/// The fuzz target's body reaches this crate by its name, as it does in fuzz/.
#[cfg(test)]
extern crate self as qqslam_capi;

/// The C ABI fuzz target's code, replayed over its kept corpus by a test below.
#[cfg(test)]
#[path = "../../fuzz/fuzz_targets/capi_body.rs"]
mod fuzz_capi_body;

/// The corpus replay the runtime's fuzz tests use too.
#[cfg(test)]
#[path = "../../fuzz/replay.rs"]
mod fuzz_replay;

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// Every file of fuzz/corpus/capi/ through the fuzz target's code (see
    /// fuzz/README.md); fails naming the files that panic.
    #[test]
    fn fuzz_corpus_replays() {
        super::fuzz_replay::replay(
            env!("CARGO_MANIFEST_DIR"),
            "capi",
            super::fuzz_capi_body::run,
        );
    }

    fn small() -> qqslam_config {
        let mut c = default_config();
        c.width = 32;
        c.height = 24;
        c.fx = 30.0;
        c.fy = 30.0;
        c.cx = 15.5;
        c.cy = 11.5;
        c.bound_min = [-2.0; 3];
        c.bound_max = [2.0; 3];
        c.voxel = 0.1;
        c.hash_log2_table_size = 10;
        c.tsdf_resolution = 16;
        c.keyframe_capacity = 1000;
        c.max_keyframes = 4;
        c
    }

    /// A tracking-only handle needs less memory than full SLAM, refuses frames
    /// until a map is loaded, refuses a map of another configuration, and then
    /// reports the first frame at the first pose without changing the map.
    #[test]
    fn tracking_only_needs_a_map_and_leaves_it_unchanged() {
        let full_cfg = small();
        let mut c = small();
        c.tracking_only = 1;
        // SAFETY (whole test): every pointer is a live local of the stated length.
        unsafe {
            let (full, track) = (qqslam_required_bytes(&full_cfg), qqslam_required_bytes(&c));
            assert!(track > 0 && track < full, "{track} vs {full}");
            let mut mem = vec![0u8; full];
            let mut h = ptr::null_mut();
            assert_eq!(
                qqslam_create(&full_cfg, mem.as_mut_ptr().cast(), full, &mut h),
                QQSLAM_OK
            );
            let mut map = vec![0u8; qqslam_map_bytes(h)];
            let mut written = 0;
            assert_eq!(
                qqslam_save_map(h, map.as_mut_ptr(), map.len(), &mut written),
                QQSLAM_OK
            );

            let mut tmem = vec![0u8; track];
            let mut t = ptr::null_mut();
            assert_eq!(
                qqslam_create(&c, tmem.as_mut_ptr().cast(), track, &mut t),
                QQSLAM_OK
            );
            let px = (c.width * c.height) as usize;
            let (rgb, depth) = (vec![128u8; 3 * px], vec![1.5f32; px]);
            let push = |t| {
                qqslam_push_frame_f32(t, rgb.as_ptr(), 3 * px, depth.as_ptr(), px, ptr::null_mut())
            };
            assert_eq!(push(t), QQSLAM_ERR_STATE);
            let mut other = map.clone();
            other[written / 2] ^= 1;
            assert_eq!(qqslam_load_map(t, other.as_ptr(), written), QQSLAM_ERR_MAP);
            assert_eq!(push(t), QQSLAM_ERR_STATE);
            assert_eq!(qqslam_load_map(t, map.as_ptr(), written), QQSLAM_OK);
            let first = qqslam_pose {
                rotation: [0.0, 0.0, 0.0, 1.0],
                translation: [0.1, -0.2, 0.3],
            };
            assert_eq!(qqslam_set_first_pose(t, &first), QQSLAM_OK);
            assert_eq!(push(t), QQSLAM_OK);
            let mut p = qqslam_pose::default();
            assert_eq!(qqslam_get_pose(t, &mut p), QQSLAM_OK);
            assert_eq!(p.translation, first.translation);
            assert_eq!(push(t), QQSLAM_OK);
            let mut again = vec![0u8; map.len()];
            let mut n = 0;
            assert_eq!(
                qqslam_save_map(t, again.as_mut_ptr(), again.len(), &mut n),
                QQSLAM_OK
            );
            assert_eq!(again[..n], map[..written], "tracking changed the map");
        }
    }

    /// CI fails when include/qqslam.h differs from what cbindgen makes of this
    /// file; `QQSLAM_BLESS=1` rewrites it.
    #[test]
    fn header_is_current() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).unwrap();
        let mut generated = Vec::new();
        cbindgen::Builder::new()
            .with_crate(dir)
            .with_config(config)
            .generate()
            .unwrap()
            .write(&mut generated);
        let path = dir.join("include/qqslam.h");
        if std::env::var_os("QQSLAM_BLESS").is_some() {
            std::fs::write(&path, &generated).unwrap();
        }
        let current = std::fs::read(&path).unwrap_or_default();
        assert!(
            current == generated,
            "capi/include/qqslam.h is out of date: run `QQSLAM_BLESS=1 cargo test --manifest-path capi/Cargo.toml header`"
        );
    }

    #[test]
    fn required_bytes_is_exact_for_create() {
        let c = small();
        // SAFETY: valid pointers to locals throughout.
        unsafe {
            let need = qqslam_required_bytes(&c);
            // The core's budget, the handle and the u16 depth buffer; nothing else.
            let slam = slam_config(&c).unwrap();
            let pixels = (c.width * c.height) as usize;
            let staging = ArenaPlan::new().with::<f32>(pixels).body_bytes();
            let handle = size_of::<qqslam>() + align_of::<qqslam>() - 1;
            eprintln!("handle: {handle} bytes");
            assert_eq!(
                need,
                Budget::for_config(&slam).unwrap().total() + staging + handle
            );
            let mut storage = vec![0u8; need + 64];
            for offset in [0usize, 1, 3, 8, 17] {
                let mut h = ptr::null_mut();
                let mem = storage.as_mut_ptr().add(offset).cast();
                assert_eq!(qqslam_create(&c, mem, need, &mut h), QQSLAM_OK);
                assert!(!h.is_null());
                let mut h2 = h;
                assert_eq!(qqslam_create(&c, mem, need - 1, &mut h2), QQSLAM_ERR_MEMORY);
                assert!(h2.is_null());
            }
        }
    }

    /// `qqslam_query` transposes blocks of points to the core's axis-major
    /// layout and back: over several blocks and a partial one, it must give
    /// what the core gives point by point.
    #[test]
    fn query_matches_the_core_point_by_point() {
        let c = small();
        let n = 2 * QUERY_BLOCK + 5;
        let mut rng = 0x9e37_79b9_u32;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 17;
            rng ^= rng << 5;
            (rng as f32 / u32::MAX as f32) * 3.0 - 1.5
        };
        let points: Vec<f32> = (0..3 * n).map(|_| next()).collect();
        let (mut sdf, mut rgb) = (vec![0.0f32; n], vec![0.0f32; 3 * n]);
        // SAFETY: valid pointers to locals; `h` is live until the end.
        unsafe {
            let need = qqslam_required_bytes(&c);
            let mut storage = vec![0u8; need];
            let mut h = ptr::null_mut();
            assert_eq!(
                qqslam_create(&c, storage.as_mut_ptr().cast(), need, &mut h),
                QQSLAM_OK
            );
            let r = qqslam_query(h, points.as_ptr(), n, sdf.as_mut_ptr(), rgb.as_mut_ptr());
            assert_eq!(r, QQSLAM_OK);
            let s = &mut *h;
            let mut spread = 0.0f32;
            for (i, p) in points.chunks_exact(3).enumerate() {
                let (mut one_sdf, mut one_rgb) = ([0.0f32], [0.0f32; 3]);
                let (model, scratch) = s.engine.model_and_scratch();
                model
                    .query(p, 1, scratch, &mut one_sdf, Some(&mut one_rgb))
                    .unwrap();
                let tol = 1e-5 * (1.0 + one_sdf[0].abs());
                assert!(
                    (sdf[i] - one_sdf[0]).abs() <= tol,
                    "point {i}: {} vs {}",
                    sdf[i],
                    one_sdf[0]
                );
                for d in 0..3 {
                    let (got, want) = (rgb[3 * i + d], one_rgb[d]);
                    assert!(
                        (got - want).abs() <= 1e-5,
                        "point {i} colour {d}: {got} vs {want}"
                    );
                }
                spread = spread.max((sdf[i] - sdf[0]).abs());
            }
            // The comparison can tell points apart.
            assert!(spread > 1e-4, "all {n} SDF values equal: {}", sdf[0]);
        }
    }

    #[test]
    fn invalid_configs_are_refused_not_panics() {
        let mut bad = [small(); 8];
        bad[0].width = 0;
        bad[1].fx = f32::NAN;
        bad[2].bound_max = bad[2].bound_min;
        bad[3].hash_levels = 1000;
        bad[4].tracking_iterations = 0;
        bad[5].max_keyframes = 1;
        bad[6].voxel = 0.0;
        bad[7].keyframe_pixel_fraction = 2.0;
        let mut storage = vec![0u8; 1 << 20];
        for c in bad {
            // SAFETY: valid pointers to locals.
            unsafe {
                assert_eq!(qqslam_required_bytes(&c), 0, "{c:?}");
                let mut h = ptr::null_mut();
                let r = qqslam_create(&c, storage.as_mut_ptr().cast(), storage.len(), &mut h);
                assert_eq!(r, QQSLAM_ERR_CONFIG, "{c:?}");
            }
        }
    }

    #[test]
    fn every_code_has_a_message() {
        for code in [QQSLAM_OK, 1, 2, 3, 4, 5, 6, 7, 8, 99, -1] {
            // SAFETY: static NUL-terminated strings.
            let m = unsafe { core::ffi::CStr::from_ptr(qqslam_error_message(code)) };
            assert!(!m.to_bytes().is_empty());
        }
    }
}
