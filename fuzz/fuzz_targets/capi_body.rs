//! The C ABI driven as a C program may drive it, within the documented
//! contract (valid, aligned pointers; every length the true length of its
//! buffer) and with everything else taken from the input: the configuration's
//! fields, the memory block's size and offset, image sizes, pixels and depths
//! (NaN and infinities included), the first pose, query points and map bytes.
//! Every call must return a defined code; no call may trap.
//!
//! Work per input is bounded so that an input runs in milliseconds: images of at
//! most 16x16, up to 3 iterations and 64 rays per optimisation, up to 3 frames,
//! memory blocks up to `MAX_BLOCK`. Counts beyond what the configuration check
//! allows are still generated (they must be refused, cheaply).

use core::ptr;
use qqslam_capi::*;

/// Largest memory block the target allocates (larger configurations only
/// exercise `qqslam_required_bytes`).
const MAX_BLOCK: usize = 24 << 20;

/// Every error code a call may return.
const CODES: [i32; 9] = [
    QQSLAM_OK,
    QQSLAM_ERR_NULL,
    QQSLAM_ERR_CONFIG,
    QQSLAM_ERR_MEMORY,
    QQSLAM_ERR_SIZE,
    QQSLAM_ERR_ARGUMENT,
    QQSLAM_ERR_STATE,
    QQSLAM_ERR_PROCESSING,
    QQSLAM_ERR_MAP,
];

/// The input as a stream of choices; past its end every value is 0.
struct Input<'a>(&'a [u8]);

impl Input<'_> {
    fn byte(&mut self) -> u8 {
        match self.0.split_first() {
            Some((&b, rest)) => {
                self.0 = rest;
                b
            }
            None => 0,
        }
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.byte(), self.byte(), self.byte(), self.byte()])
    }
    /// Up to `max`, or (one time in sixteen) any `u32`, mostly out of range.
    fn count(&mut self, max: u32) -> u32 {
        let b = self.byte();
        if b & 0x0F == 0x0F {
            self.u32()
        } else {
            u32::from(self.byte()) % (max + 1)
        }
    }
    /// `typical` scaled, one of the IEEE special values, or any bit pattern.
    fn float(&mut self, typical: f32) -> f32 {
        match self.byte() % 16 {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => f32::NEG_INFINITY,
            3 => 0.0,
            4 => -typical,
            5 => f32::from_bits(self.u32()),
            6 => f32::MIN_POSITIVE,
            7 => f32::MAX,
            n => typical * f32::from(self.byte()) / 128.0 + f32::from(n - 8) * 0.01,
        }
    }
    fn flag(&mut self) -> bool {
        self.byte() & 1 != 0
    }
}

/// A configuration near a tiny valid one, every field possibly disturbed.
fn config(r: &mut Input<'_>) -> qqslam_config {
    // SAFETY: every field is an integer or a float, for which zero bits are valid.
    let mut c: qqslam_config = unsafe { core::mem::zeroed() };
    // SAFETY: a valid, aligned pointer to a local.
    let code = unsafe { qqslam_config_default(&mut c) };
    assert_eq!(code, QQSLAM_OK);
    let disturb = r.flag();
    c.width = 4 + u32::from(r.byte() % 13);
    c.height = 4 + u32::from(r.byte() % 13);
    c.fx = 10.0;
    c.fy = 10.0;
    c.cx = (c.width as f32 - 1.0) / 2.0;
    c.cy = (c.height as f32 - 1.0) / 2.0;
    c.bound_min = [-1.5; 3];
    c.bound_max = [1.5; 3];
    c.voxel = 0.2;
    c.hash_levels = 4;
    c.hash_log2_table_size = 8;
    c.codebook_size = 16;
    c.tsdf_enabled = u32::from(r.flag());
    c.tsdf_resolution = 8;
    c.sdf_hidden = 8;
    c.color_hidden = 8;
    c.stratified_samples = 8;
    c.surface_samples = 4;
    c.chunk_rays = 16;
    c.tracking_iterations = 2;
    c.tracking_rays = 32;
    c.border = 0;
    c.init_iterations = 2;
    c.init_rays = 32;
    c.mapping_iterations = 1;
    c.mapping_rays = 32;
    c.keyframe_every = 1 + u32::from(r.byte() % 3);
    c.keyframe_capacity = 2048;
    c.max_keyframes = 4;
    c.depth_u16 = u32::from(r.flag());
    c.seed = u64::from(r.u32());
    if !disturb {
        return c;
    }
    // Each field: kept, or replaced by the input.
    let mut fields = r.u32() as u64 | (u64::from(r.u32()) << 32);
    let mut take = || {
        let t = fields & 1 != 0;
        fields >>= 1;
        t
    };
    macro_rules! set {
        ($field:expr, $value:expr) => {
            if take() {
                $field = $value;
            }
        };
    }
    set!(c.width, r.count(16));
    set!(c.height, r.count(16));
    set!(c.fx, r.float(10.0));
    set!(c.fy, r.float(10.0));
    set!(c.cx, r.float(8.0));
    set!(c.cy, r.float(8.0));
    for i in 0..3 {
        set!(c.bound_min[i], r.float(-1.5));
        set!(c.bound_max[i], r.float(1.5));
    }
    set!(c.voxel, r.float(0.2));
    set!(c.hash_levels, r.count(8));
    set!(c.hash_log2_table_size, r.count(12));
    set!(c.codebook_size, r.count(64));
    set!(c.tsdf_enabled, r.u32());
    set!(c.tsdf_resolution, r.count(16));
    set!(c.tsdf_truncation_voxels, r.float(3.0));
    set!(c.sdf_hidden, r.count(16));
    set!(c.color_hidden, r.count(16));
    set!(c.near, r.float(0.1));
    set!(c.far, r.float(4.0));
    set!(c.stratified_samples, r.count(16));
    set!(c.surface_samples, r.count(8));
    set!(c.chunk_rays, r.count(64));
    set!(c.tracking_iterations, r.count(3));
    set!(c.tracking_rays, r.count(64));
    set!(c.border, r.count(4));
    set!(c.init_iterations, r.count(3));
    set!(c.init_rays, r.count(64));
    set!(c.mapping_iterations, r.count(3));
    set!(c.mapping_rays, r.count(64));
    set!(c.keyframe_every, r.count(3));
    set!(c.keyframe_capacity, r.count(4096));
    set!(c.max_keyframes, r.count(6));
    set!(c.keyframe_pixel_fraction, r.float(0.5));
    set!(c.depth_u16, r.u32());
    c
}

/// Whether `c` bounds the work of one input as the module promises (the
/// configuration check allows much more; such configurations are only sized).
fn cheap(c: &qqslam_config) -> bool {
    let iterations = [
        c.tracking_iterations,
        c.init_iterations,
        c.mapping_iterations,
    ];
    let rays = [c.tracking_rays, c.init_rays, c.mapping_rays, c.chunk_rays];
    c.width <= 16
        && c.height <= 16
        && iterations.iter().all(|&n| n <= 3)
        && rays.iter().all(|&n| n <= 64)
        && c.stratified_samples + c.surface_samples <= 32
}

fn pose(r: &mut Input<'_>) -> qqslam_pose {
    qqslam_pose {
        rotation: [r.float(0.0), r.float(0.0), r.float(0.0), r.float(1.0)],
        translation: [r.float(0.1), r.float(0.1), r.float(-1.0)],
    }
}

/// A length near `exact`: mostly exact, sometimes off by a little.
fn length(r: &mut Input<'_>, exact: usize) -> usize {
    match r.byte() % 8 {
        0 => exact.saturating_sub(1),
        1 => exact + 1,
        2 => 0,
        _ => exact,
    }
}

fn check(code: i32) {
    assert!(CODES.contains(&code), "undefined return code {code}");
}

pub fn run(data: &[u8]) {
    let mut r = Input(data);
    let c = config(&mut r);
    // SAFETY (this and every call below): pointers to live locals or to Vecs of
    // exactly the lengths passed, with their element types' alignment.
    let need = unsafe { qqslam_required_bytes(&c) };
    if need == 0 || need > MAX_BLOCK || !cheap(&c) {
        return;
    }
    let offset = usize::from(r.byte() % 16);
    let len = match r.byte() % 8 {
        0 => need - 1,
        1 => need / 2,
        _ => need,
    };
    let mut block = vec![0u8; offset + len];
    let mut h: *mut qqslam = ptr::null_mut();
    let code = unsafe { qqslam_create(&c, block.as_mut_ptr().add(offset).cast(), len, &mut h) };
    check(code);
    if code != QQSLAM_OK {
        assert!(h.is_null(), "a failed create returns no handle");
        return;
    }
    assert!(len >= need, "create accepted a block smaller than required");
    if r.flag() {
        check(unsafe { qqslam_set_first_pose(h, &pose(&mut r)) });
    }
    let pixels = (c.width * c.height) as usize;
    let frames = r.byte() % 4;
    for _ in 0..frames {
        let rgb: Vec<u8> = (0..length(&mut r, 3 * pixels)).map(|_| r.byte()).collect();
        let mut info = qqslam_frame_info::default();
        let code = if r.flag() {
            let depth: Vec<u16> = (0..length(&mut r, pixels))
                .map(|_| u16::from(r.byte()) * 40)
                .collect();
            let scale = r.float(1000.0);
            unsafe {
                qqslam_push_frame_u16(
                    h,
                    rgb.as_ptr(),
                    rgb.len(),
                    depth.as_ptr(),
                    depth.len(),
                    scale,
                    &mut info,
                )
            }
        } else {
            let depth: Vec<f32> = (0..length(&mut r, pixels)).map(|_| r.float(1.0)).collect();
            unsafe {
                qqslam_push_frame_f32(
                    h,
                    rgb.as_ptr(),
                    rgb.len(),
                    depth.as_ptr(),
                    depth.len(),
                    &mut info,
                )
            }
        };
        check(code);
        check(unsafe { qqslam_last_error(h) });
    }
    let mut p = qqslam_pose::default();
    check(unsafe { qqslam_get_pose(h, &mut p) });
    let mut m = [0f32; 16];
    let m_len = length(&mut r, 16).min(16);
    check(unsafe { qqslam_get_pose_matrix(h, m.as_mut_ptr(), m_len) });
    let n = usize::from(r.byte() % 8);
    let points: Vec<f32> = (0..3 * n).map(|_| r.float(1.0)).collect();
    let mut sdf = vec![0f32; n];
    let mut colour = vec![0f32; 3 * n];
    let colour_ptr = if r.flag() {
        colour.as_mut_ptr()
    } else {
        ptr::null_mut()
    };
    check(unsafe { qqslam_query(h, points.as_ptr(), n, sdf.as_mut_ptr(), colour_ptr) });
    let map_len = unsafe { qqslam_map_bytes(h) };
    let mut map = vec![0u8; length(&mut r, map_len)];
    let mut written = 0usize;
    let code = unsafe { qqslam_save_map(h, map.as_mut_ptr(), map.len(), &mut written) };
    check(code);
    if code == QQSLAM_OK {
        assert!(written <= map.len());
        map.truncate(written);
        // The rest of the input edits the saved map (XOR), or replaces it.
        if r.flag() {
            map = r.0.to_vec();
        } else {
            for (i, &x) in r.0.iter().enumerate() {
                if let Some(b) = map.get_mut(i * 97 % written.max(1)) {
                    *b ^= x;
                }
            }
        }
        check(unsafe { qqslam_load_map(h, map.as_ptr(), map.len()) });
        check(unsafe { qqslam_get_pose(h, &mut p) });
    }
}
