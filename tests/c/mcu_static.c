/* The small-memory configuration as firmware runs it: one static arena, no
 * malloc anywhere in the SLAM path, frames streamed one at a time into static
 * buffers. Built and run by std-runtime/tests/c_abi.rs; `valgrind
 * --tool=callgrind` on it gives the instructions per frame in docs/RESULTS.md.
 *
 * usage: mcu_static DIR FRAMES RMSE_BOUND_M
 *
 * DIR is in the layout slam_smoke.c documents (meta.txt, frames.raw), at
 * 160x120 or smaller. The configuration is the `mcu` preset of the qqslam
 * tool (std-runtime/presets/mcu.toml); the program checks that the handle and
 * the system fit in its 512 KiB arena, tracks FRAMES frames with the first
 * pose given as ground truth, and checks the translational RMSE against the
 * ground truth. Exit status 0 only when every check passed. */
#include "qqslam.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#define ARENA_BYTES (512u * 1024u)
#define MAX_PIXELS (160u * 120u)

/* Everything the library uses lives here; 64-byte aligned like a DMA region. */
static uint8_t arena[ARENA_BYTES] __attribute__((aligned(64)));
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
  c->tracking_rays = 96;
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

int main(int argc, char **argv) {
  if (argc != 4) {
    fprintf(stderr, "usage: %s DIR FRAMES RMSE_BOUND_M\n", argv[0]);
    return 2;
  }
  const char *dir = argv[1];
  unsigned frames = (unsigned)strtoul(argv[2], NULL, 10);
  double bound = strtod(argv[3], NULL);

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
  if (px > MAX_PIXELS || frames > total || frames == 0) {
    fprintf(stderr, "%s: %ux%u, %u frames: want at most %u pixels and %u frames\n",
            path, cfg.width, cfg.height, total, MAX_PIXELS, total);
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
  double sq = 0.0, worst = 0.0;
  for (unsigned i = 0; i < frames; i++) {
    qqslam_pose gt, est;
    if (fscanf(meta, "%f %f %f %f %f %f %f", &gt.translation[0],
               &gt.translation[1], &gt.translation[2], &gt.rotation[0],
               &gt.rotation[1], &gt.rotation[2], &gt.rotation[3]) != 7 ||
        fread(rgb, 1, 3 * px, raw) != 3 * px ||
        fread(depth_raw, sizeof depth_raw[0], px, raw) != px) {
      fprintf(stderr, "%s: frame %u is missing\n", dir, i);
      return 2;
    }
    /* frames.raw is little-endian, like the hosts this test runs on. */
    for (size_t j = 0; j < px; j++)
      depth[j] = depth_raw[j] / depth_scale;
    if (i == 0 && (rc = qqslam_set_first_pose(h, &gt)) != QQSLAM_OK) {
      fprintf(stderr, "qqslam_set_first_pose: %s\n", qqslam_error_message(rc));
      return 1;
    }
    rc = qqslam_push_frame_f32(h, rgb, 3 * px, depth, px, NULL);
    if (rc == QQSLAM_OK)
      rc = qqslam_get_pose(h, &est);
    if (rc != QQSLAM_OK) {
      fprintf(stderr, "frame %u: %s\n", i, qqslam_error_message(rc));
      return 1;
    }
    double e2 = 0.0;
    for (int k = 0; k < 3; k++) {
      double d = (double)est.translation[k] - gt.translation[k];
      e2 += d * d;
    }
    sq += e2;
    if (sqrt(e2) > worst)
      worst = sqrt(e2);
  }
  fclose(raw);
  fclose(meta);
  double rmse = sqrt(sq / frames);
  printf("%u frames: translational RMSE %.2f cm (worst %.2f cm), bound %.2f cm\n",
         frames, 100.0 * rmse, 100.0 * worst, 100.0 * bound);
  if (!(rmse <= bound) || need > ARENA_BYTES) {
    fprintf(stderr, "FAIL\n");
    return 1;
  }
  printf("mcu static-arena checks passed\n");
  return 0;
}
