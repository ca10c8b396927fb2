/* The small-memory configuration as firmware runs it: one static arena, no
 * malloc anywhere in the SLAM path, frames streamed one at a time into static
 * buffers. Built and run by std-runtime/tests/c_abi.rs; `valgrind
 * --tool=callgrind` on it gives the instructions per frame in docs/RESULTS.md.
 *
 * usage: mcu_static DIR FRAMES RMSE_BOUND_M [TRACKING_ONLY_BOUND_M]
 *
 * DIR is in the layout slam_smoke.c documents (meta.txt, frames.raw), at
 * 160x120 or smaller. The configuration is the `mcu` preset of the qqslam
 * tool (std-runtime/presets/mcu.toml); the program checks that the handle and
 * the system fit in its 512 KiB arena, tracks and maps FRAMES frames with the
 * first pose given as ground truth, and checks the translational RMSE against
 * the ground truth. Then, given the fourth argument, as a device that receives
 * a map: it saves the map
 * into a static buffer, creates a tracking-only handle (no mapping) in a
 * second, smaller static arena, loads the map and tracks the same frames in
 * reverse order, starting at the full system's pose of the last frame (the
 * map's own frame), with its own RMSE bound against ground truth.
 * Exit status 0 only when every check passed. */
#include "qqslam.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#define ARENA_BYTES (512u * 1024u)
#define TRACKING_ARENA_BYTES (256u * 1024u)
#define MAP_BYTES (256u * 1024u)
#define MAX_PIXELS (160u * 120u)
#define MAX_FRAMES 1000u

/* Everything the library uses lives here; 64-byte aligned like a DMA region. */
static uint8_t arena[ARENA_BYTES] __attribute__((aligned(64)));
/* The tracking-only handle's memory and the saved map it loads. */
static uint8_t tracking_arena[TRACKING_ARENA_BYTES] __attribute__((aligned(64)));
static uint8_t map[MAP_BYTES];
static qqslam_pose gt[MAX_FRAMES];
/* The full system's poses: the map's own frame. */
static qqslam_pose mapped[MAX_FRAMES];
/* The camera's buffers: one frame at a time, as a sensor driver delivers them. */
static uint8_t rgb[3 * MAX_PIXELS];
static uint16_t depth_raw[MAX_PIXELS];
static float depth[MAX_PIXELS];

/* The `mcu` preset (std-runtime/presets/mcu.toml) on top of the defaults. */
static void mcu_config(qqslam_config *c) {
  qqslam_config_default(c);
  c->voxel = 0.08f;
  c->hash_levels = 8;
  c->hash_log2_table_size = 10;
  c->hash_base_resolution = 4;
  c->codebook_size = 64;
  c->tsdf_resolution = 16;
  c->tsdf_truncation_voxels = 2.0f;
  c->sdf_hidden = 16;
  c->color_hidden = 16;
  c->far = 6.0f;
  c->stratified_samples = 16;
  c->surface_samples = 4;
  c->truncation = 0.05f;
  c->chunk_rays = 1;
  c->tracking_iterations = 15;
  c->tracking_rays = 192;
  c->border = 4;
  c->init_iterations = 300;
  c->init_rays = 192;
  c->mapping_iterations = 20;
  c->mapping_rays = 192;
  c->keyframe_every = 3;
  c->keyframe_capacity = 6144;
  c->max_keyframes = 16;
  c->depth_u16 = 0;
}

/* Reads frame i of frames.raw into the static buffers (depth in metres). */
static int read_frame(FILE *raw, unsigned i, size_t px, float depth_scale) {
  long size = (long)(3 * px + sizeof depth_raw[0] * px);
  if (fseek(raw, (long)i * size, SEEK_SET) != 0 ||
      fread(rgb, 1, 3 * px, raw) != 3 * px ||
      fread(depth_raw, sizeof depth_raw[0], px, raw) != px)
    return 0;
  /* frames.raw is little-endian, like the hosts this test runs on. */
  for (size_t j = 0; j < px; j++)
    depth[j] = depth_raw[j] / depth_scale;
  return 1;
}

/* Adds the squared translational error of est against gt. */
static void accumulate(const qqslam_pose *est, const qqslam_pose *gt, double *sq,
                       double *worst) {
  double e2 = 0.0;
  for (int k = 0; k < 3; k++) {
    double d = (double)est->translation[k] - gt->translation[k];
    e2 += d * d;
  }
  *sq += e2;
  if (sqrt(e2) > *worst)
    *worst = sqrt(e2);
}

int main(int argc, char **argv) {
  if (argc != 4 && argc != 5) {
    fprintf(stderr, "usage: %s DIR FRAMES RMSE_BOUND_M [TRACKING_ONLY_BOUND_M]\n", argv[0]);
    return 2;
  }
  const char *dir = argv[1];
  unsigned frames = (unsigned)strtoul(argv[2], NULL, 10);
  double bound = strtod(argv[3], NULL);
  int tracking_pass = argc == 5;
  double tracking_bound = tracking_pass ? strtod(argv[4], NULL) : 0.0;

  char path[4096];
  snprintf(path, sizeof path, "%s/meta.txt", dir);
  FILE *meta = fopen(path, "r");
  if (!meta) {
    fprintf(stderr, "cannot open %s\n", path);
    return 2;
  }
  qqslam_config cfg;
  mcu_config(&cfg);
  unsigned total;
  float depth_scale;
  if (fscanf(meta, "%u %u %f %f %f %f %f %u", &cfg.width, &cfg.height, &cfg.fx,
             &cfg.fy, &cfg.cx, &cfg.cy, &depth_scale, &total) != 8 ||
      fscanf(meta, "%f %f %f %f %f %f", &cfg.bound_min[0], &cfg.bound_min[1],
             &cfg.bound_min[2], &cfg.bound_max[0], &cfg.bound_max[1],
             &cfg.bound_max[2]) != 6) {
    fprintf(stderr, "bad %s\n", path);
    return 2;
  }
  size_t px = (size_t)cfg.width * cfg.height;
  if (px > MAX_PIXELS || frames > total || frames == 0 || frames > MAX_FRAMES) {
    fprintf(stderr, "%s: %ux%u, %u frames: want at most %u pixels and %u frames\n",
            path, cfg.width, cfg.height, total, MAX_PIXELS,
            total < MAX_FRAMES ? total : MAX_FRAMES);
    return 2;
  }

  size_t need = qqslam_required_bytes(&cfg);
  if (need == 0) {
    fprintf(stderr, "invalid configuration: %s\n",
            qqslam_config_invalid_field(&cfg));
    return 1;
  }
  printf("mcu configuration: %zu bytes (%.1f KiB) of the %u KiB arena\n", need,
         need / 1024.0, ARENA_BYTES / 1024u);
  qqslam *h = NULL;
  int rc = qqslam_create(&cfg, arena, sizeof arena, &h);
  if (rc != QQSLAM_OK) {
    fprintf(stderr, "qqslam_create: %s\n", qqslam_error_message(rc));
    return 1;
  }

  snprintf(path, sizeof path, "%s/frames.raw", dir);
  FILE *raw = fopen(path, "rb");
  if (!raw) {
    fprintf(stderr, "cannot open %s\n", path);
    return 2;
  }
  for (unsigned i = 0; i < frames; i++) {
    qqslam_pose *p = &gt[i];
    if (fscanf(meta, "%f %f %f %f %f %f %f", &p->translation[0],
               &p->translation[1], &p->translation[2], &p->rotation[0],
               &p->rotation[1], &p->rotation[2], &p->rotation[3]) != 7) {
      fprintf(stderr, "%s: pose %u is missing\n", path, i);
      return 2;
    }
  }
  fclose(meta);
  double sq = 0.0, worst = 0.0;
  for (unsigned i = 0; i < frames; i++) {
    qqslam_pose *est = &mapped[i];
    if (!read_frame(raw, i, px, depth_scale)) {
      fprintf(stderr, "%s: frame %u is missing\n", dir, i);
      return 2;
    }
    if (i == 0 && (rc = qqslam_set_first_pose(h, &gt[0])) != QQSLAM_OK) {
      fprintf(stderr, "qqslam_set_first_pose: %s\n", qqslam_error_message(rc));
      return 1;
    }
    rc = qqslam_push_frame_f32(h, rgb, 3 * px, depth, px, NULL);
    if (rc == QQSLAM_OK)
      rc = qqslam_get_pose(h, est);
    if (rc != QQSLAM_OK) {
      fprintf(stderr, "frame %u: %s\n", i, qqslam_error_message(rc));
      return 1;
    }
    accumulate(est, &gt[i], &sq, &worst);
  }
  double rmse = sqrt(sq / frames);
  printf("%u frames: translational RMSE %.2f cm (worst %.2f cm), bound %.2f cm\n",
         frames, 100.0 * rmse, 100.0 * worst, 100.0 * bound);
  int ok = rmse <= bound && need <= ARENA_BYTES;
  if (!tracking_pass) {
    fclose(raw);
    if (!ok) {
      fprintf(stderr, "FAIL\n");
      return 1;
    }
    printf("mcu static-arena checks passed\n");
    return 0;
  }

  /* The device that only tracks: the map moves over in a buffer. */
  size_t map_len = 0;
  rc = qqslam_save_map(h, map, sizeof map, &map_len);
  if (rc != QQSLAM_OK) {
    fprintf(stderr, "qqslam_save_map (%zu bytes needed): %s\n", qqslam_map_bytes(h),
            qqslam_error_message(rc));
    return 1;
  }
  qqslam_config track_cfg = cfg;
  track_cfg.tracking_only = 1;
  size_t track_need = qqslam_required_bytes(&track_cfg);
  printf("tracking only: %zu bytes (%.1f KiB) of the %u KiB arena, map %zu bytes\n",
         track_need, track_need / 1024.0, TRACKING_ARENA_BYTES / 1024u, map_len);
  qqslam *t = NULL;
  rc = qqslam_create(&track_cfg, tracking_arena, sizeof tracking_arena, &t);
  if (rc != QQSLAM_OK) {
    fprintf(stderr, "qqslam_create (tracking only): %s\n", qqslam_error_message(rc));
    return 1;
  }
  rc = qqslam_push_frame_f32(t, rgb, 3 * px, depth, px, NULL);
  if (rc != QQSLAM_ERR_STATE) {
    fprintf(stderr, "a tracking-only frame before the map: got %d, want %d\n", rc,
            QQSLAM_ERR_STATE);
    ok = 0;
  }
  if ((rc = qqslam_load_map(t, map, map_len)) != QQSLAM_OK ||
      (rc = qqslam_set_first_pose(t, &mapped[frames - 1])) != QQSLAM_OK) {
    fprintf(stderr, "tracking-only setup: %s\n", qqslam_error_message(rc));
    return 1;
  }
  sq = 0.0;
  worst = 0.0;
  double sq_map = 0.0, worst_map = 0.0;
  for (unsigned n = 0; n < frames; n++) {
    unsigned i = frames - 1 - n;
    qqslam_pose est;
    if (!read_frame(raw, i, px, depth_scale)) {
      fprintf(stderr, "%s: frame %u is missing\n", dir, i);
      return 2;
    }
    rc = qqslam_push_frame_f32(t, rgb, 3 * px, depth, px, NULL);
    if (rc == QQSLAM_OK)
      rc = qqslam_get_pose(t, &est);
    if (rc != QQSLAM_OK) {
      fprintf(stderr, "tracking-only frame %u: %s\n", i, qqslam_error_message(rc));
      return 1;
    }
    accumulate(&est, &gt[i], &sq, &worst);
    accumulate(&est, &mapped[i], &sq_map, &worst_map);
  }
  fclose(raw);
  rmse = sqrt(sq / frames);
  printf("tracking only, %u frames in reverse from the map's last pose: translational "
         "RMSE %.2f cm (worst %.2f cm) against ground truth, bound %.2f cm; %.2f cm "
         "(worst %.2f cm) against the poses the map was built with\n",
         frames, 100.0 * rmse, 100.0 * worst, 100.0 * tracking_bound,
         100.0 * sqrt(sq_map / frames), 100.0 * worst_map);
  ok = ok && rmse <= tracking_bound && track_need <= TRACKING_ARENA_BYTES;
  if (!ok) {
    fprintf(stderr, "FAIL\n");
    return 1;
  }
  printf("mcu static-arena checks passed\n");
  return 0;
}
