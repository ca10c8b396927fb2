/* End-to-end test of the qqslam C ABI, built and run by
 * std-runtime/tests/c_abi.rs (natively and under valgrind).
 *
 * usage: slam_smoke DIR FRAMES INIT_ITERATIONS RMSE_BOUND_M [quick]
 *
 * `quick` shrinks every size (rays, iterations, hash table, TSDF) and takes a
 * keyframe every 2 frames, so that a valgrind run of 3 frames still reaches map
 * initialisation, tracking, bundle adjustment and TSDF re-fusion in minutes.
 *
 * DIR holds a sequence converted from fixtures/synthetic-tum by the Rust test:
 *   meta.txt    width height fx fy cx cy depth_scale frames
 *               bmin_x bmin_y bmin_z bmax_x bmax_y bmax_z
 *               then one ground-truth pose per frame: tx ty tz qx qy qz qw
 *   frames.raw  per frame: RGB8 (3*w*h bytes), then depth u16 little-endian (w*h).
 *
 * It exercises the error paths (NULL pointers, invalid configuration, too small
 * memory, wrong sizes, wrong state), runs tracking and mapping over FRAMES
 * frames in memory it malloc'd itself, checks the translational RMSE against
 * ground truth (the first pose is given as ground truth, so no alignment is
 * needed), and queries the SDF. Exit status 0 only when every check passed. */
#include "qqslam.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int failures = 0;

#define CHECK(cond, ...)                                                       \
  do {                                                                         \
    if (!(cond)) {                                                             \
      fprintf(stderr, "FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond);          \
      fprintf(stderr, __VA_ARGS__);                                            \
      fprintf(stderr, "\n");                                                   \
      failures++;                                                              \
    }                                                                          \
  } while (0)

#define CHECK_CODE(expr, want)                                                 \
  do {                                                                         \
    int got_ = (expr);                                                         \
    CHECK(got_ == (want), "got %d (%s), want %d", got_,                        \
          qqslam_error_message(got_), (want));                                 \
  } while (0)

typedef struct {
  uint32_t width, height, frames;
  float fx, fy, cx, cy, depth_scale;
  float bmin[3], bmax[3];
  qqslam_pose *gt;
  uint8_t *rgb;    /* frames * 3*w*h */
  uint16_t *depth; /* frames * w*h */
} sequence;

static int load(const char *dir, sequence *s) {
  char path[4096];
  snprintf(path, sizeof path, "%s/meta.txt", dir);
  FILE *f = fopen(path, "r");
  if (!f) {
    fprintf(stderr, "cannot open %s\n", path);
    return 0;
  }
  int ok = fscanf(f, "%u %u %f %f %f %f %f %u", &s->width, &s->height, &s->fx,
                  &s->fy, &s->cx, &s->cy, &s->depth_scale, &s->frames) == 8 &&
           fscanf(f, "%f %f %f %f %f %f", &s->bmin[0], &s->bmin[1],
                  &s->bmin[2], &s->bmax[0], &s->bmax[1], &s->bmax[2]) == 6;
  s->gt = ok ? calloc(s->frames, sizeof *s->gt) : NULL;
  for (uint32_t i = 0; ok && s->gt && i < s->frames; i++) {
    qqslam_pose *p = &s->gt[i];
    ok = fscanf(f, "%f %f %f %f %f %f %f", &p->translation[0],
                &p->translation[1], &p->translation[2], &p->rotation[0],
                &p->rotation[1], &p->rotation[2], &p->rotation[3]) == 7;
  }
  fclose(f);
  if (!ok || !s->gt) {
    fprintf(stderr, "bad %s\n", path);
    return 0;
  }
  size_t px = (size_t)s->width * s->height;
  s->rgb = malloc(s->frames * 3 * px);
  s->depth = malloc(s->frames * px * sizeof(uint16_t));
  snprintf(path, sizeof path, "%s/frames.raw", dir);
  f = fopen(path, "rb");
  if (!f || !s->rgb || !s->depth) {
    fprintf(stderr, "cannot open %s\n", path);
    if (f)
      fclose(f);
    return 0;
  }
  for (uint32_t i = 0; i < s->frames && ok; i++) {
    uint8_t le[2];
    ok = fread(s->rgb + i * 3 * px, 1, 3 * px, f) == 3 * px;
    for (size_t j = 0; ok && j < px; j++) {
      ok = fread(le, 1, 2, f) == 2;
      s->depth[i * px + j] = (uint16_t)(le[0] | (le[1] << 8));
    }
  }
  fclose(f);
  return ok;
}

static void release(sequence *s) {
  free(s->gt);
  free(s->rgb);
  free(s->depth);
}

/* Rotates v by the unit quaternion q (x, y, z, w). */
static void rotate(const float q[4], const float v[3], float out[3]) {
  float x = q[0], y = q[1], z = q[2], w = q[3];
  float tx = 2 * (y * v[2] - z * v[1]);
  float ty = 2 * (z * v[0] - x * v[2]);
  float tz = 2 * (x * v[1] - y * v[0]);
  out[0] = v[0] + w * tx + (y * tz - z * ty);
  out[1] = v[1] + w * ty + (z * tx - x * tz);
  out[2] = v[2] + w * tz + (x * ty - y * tx);
}

/* Errors that need no system: NULL pointers and invalid configurations. */
static void check_errors_without_memory(const qqslam_config *good) {
  qqslam *h = (qqslam *)&h; /* must be reset to NULL on failure */
  qqslam_config bad = *good;
  char small[256];

  CHECK_CODE(qqslam_config_default(NULL), QQSLAM_ERR_NULL);
  CHECK(qqslam_required_bytes(NULL) == 0, "NULL config has a size");
  CHECK_CODE(qqslam_create(NULL, small, sizeof small, &h), QQSLAM_ERR_NULL);
  CHECK(h == NULL, "handle not reset on failure");
  CHECK_CODE(qqslam_create(good, NULL, 1 << 20, &h), QQSLAM_ERR_NULL);
  CHECK_CODE(qqslam_create(good, small, sizeof small, NULL), QQSLAM_ERR_NULL);
  CHECK_CODE(qqslam_create(good, small, sizeof small, &h), QQSLAM_ERR_MEMORY);
  CHECK(h == NULL, "handle set although memory was too small");

  CHECK(qqslam_config_invalid_field(good) == NULL, "valid config blamed: %s",
        qqslam_config_invalid_field(good));
  CHECK(qqslam_config_invalid_field(NULL) == NULL, "NULL config blamed");
  bad.width = 0;
  CHECK(qqslam_required_bytes(&bad) == 0, "zero width accepted");
  CHECK_CODE(qqslam_create(&bad, small, sizeof small, &h), QQSLAM_ERR_CONFIG);
  CHECK(qqslam_config_invalid_field(&bad) != NULL &&
            strcmp(qqslam_config_invalid_field(&bad), "width") == 0,
        "invalid field: %s", qqslam_config_invalid_field(&bad));
  bad = *good;
  bad.fx = NAN;
  CHECK_CODE(qqslam_create(&bad, small, sizeof small, &h), QQSLAM_ERR_CONFIG);
  CHECK(qqslam_config_invalid_field(&bad) != NULL &&
            strcmp(qqslam_config_invalid_field(&bad), "fx") == 0,
        "invalid field: %s", qqslam_config_invalid_field(&bad));
  bad = *good;
  bad.hash_levels = 1000;
  CHECK_CODE(qqslam_create(&bad, small, sizeof small, &h), QQSLAM_ERR_CONFIG);
  CHECK(qqslam_config_invalid_field(&bad) != NULL &&
            strcmp(qqslam_config_invalid_field(&bad), "hash_levels") == 0,
        "invalid field: %s", qqslam_config_invalid_field(&bad));
  bad = *good;
  bad.tracking_iterations = 0;
  CHECK_CODE(qqslam_create(&bad, small, sizeof small, &h), QQSLAM_ERR_CONFIG);
  CHECK(qqslam_config_invalid_field(&bad) != NULL &&
            strcmp(qqslam_config_invalid_field(&bad), "tracking_iterations") == 0,
        "invalid field: %s", qqslam_config_invalid_field(&bad));
  bad = *good;
  bad.max_keyframes = 1;
  CHECK_CODE(qqslam_create(&bad, small, sizeof small, &h), QQSLAM_ERR_CONFIG);
  CHECK(qqslam_config_invalid_field(&bad) != NULL &&
            strcmp(qqslam_config_invalid_field(&bad), "max_keyframes") == 0,
        "invalid field: %s", qqslam_config_invalid_field(&bad));

  CHECK_CODE(qqslam_last_error(NULL), QQSLAM_ERR_NULL);
  CHECK_CODE(qqslam_push_frame_f32(NULL, NULL, 0, NULL, 0, NULL),
             QQSLAM_ERR_NULL);
  CHECK(strlen(qqslam_error_message(QQSLAM_ERR_MEMORY)) > 0, "empty message");
  CHECK(strcmp(qqslam_error_message(12345), "unknown qqslam error code") == 0,
        "unknown code message: %s", qqslam_error_message(12345));
}

/* Errors on a live handle: wrong sizes, NULL buffers, bad values, wrong state. */
static void check_handle_errors(qqslam *h, const sequence *s) {
  size_t px = (size_t)s->width * s->height;
  qqslam_pose pose;
  float m[16], sdf[2], bad_pts[6] = {0, 0, 0, NAN, 0, 0};

  CHECK_CODE(qqslam_get_pose(h, &pose), QQSLAM_ERR_STATE);
  CHECK_CODE(qqslam_last_error(h), QQSLAM_ERR_STATE);
  CHECK_CODE(qqslam_push_frame_u16(h, s->rgb, 3 * px - 1, s->depth, px,
                                   s->depth_scale, NULL),
             QQSLAM_ERR_SIZE);
  CHECK_CODE(qqslam_last_error(h), QQSLAM_ERR_SIZE);
  CHECK_CODE(qqslam_push_frame_u16(h, s->rgb, 3 * px, s->depth, px + 1,
                                   s->depth_scale, NULL),
             QQSLAM_ERR_SIZE);
  CHECK_CODE(qqslam_push_frame_u16(h, NULL, 3 * px, s->depth, px,
                                   s->depth_scale, NULL),
             QQSLAM_ERR_NULL);
  CHECK_CODE(qqslam_push_frame_u16(h, s->rgb, 3 * px, s->depth, px, 0.0f,
                                   NULL),
             QQSLAM_ERR_ARGUMENT);
  CHECK_CODE(qqslam_push_frame_u16(h, s->rgb, 3 * px, s->depth, px, NAN,
                                   NULL),
             QQSLAM_ERR_ARGUMENT);
  CHECK_CODE(qqslam_set_first_pose(h, NULL), QQSLAM_ERR_NULL);
  CHECK_CODE(qqslam_set_frame_interval(NULL, 0.1f), QQSLAM_ERR_NULL);
  CHECK_CODE(qqslam_set_frame_interval(h, 0.0f), QQSLAM_ERR_ARGUMENT);
  CHECK_CODE(qqslam_set_frame_interval(h, -1.0f), QQSLAM_ERR_ARGUMENT);
  CHECK_CODE(qqslam_set_frame_interval(h, NAN), QQSLAM_ERR_ARGUMENT);
  CHECK_CODE(qqslam_get_pose_matrix(h, m, 15), QQSLAM_ERR_SIZE);
  CHECK_CODE(qqslam_query(h, bad_pts, 2, sdf, NULL), QQSLAM_ERR_ARGUMENT);
  CHECK_CODE(qqslam_query(h, NULL, 2, sdf, NULL), QQSLAM_ERR_NULL);
  CHECK_CODE(qqslam_query(h, NULL, 0, NULL, NULL), QQSLAM_OK);
  /* A failed call leaves the handle usable: nothing was processed. */
  CHECK_CODE(qqslam_get_pose(h, &pose), QQSLAM_ERR_STATE);
}

int main(int argc, char **argv) {
  int quick = argc == 6 && strcmp(argv[5], "quick") == 0;
  if (argc != 5 && !quick) {
    fprintf(stderr, "usage: %s DIR FRAMES INIT_ITERATIONS RMSE_BOUND_M [quick]\n",
            argv[0]);
    return 2;
  }
  sequence s = {0};
  if (!load(argv[1], &s)) {
    release(&s);
    return 2;
  }
  uint32_t frames = (uint32_t)atoi(argv[2]);
  if (frames > s.frames)
    frames = s.frames;
  float bound = (float)atof(argv[4]);
  size_t px = (size_t)s.width * s.height;

  qqslam_config cfg;
  CHECK_CODE(qqslam_config_default(&cfg), QQSLAM_OK);
  cfg.width = s.width;
  cfg.height = s.height;
  cfg.fx = s.fx;
  cfg.fy = s.fy;
  cfg.cx = s.cx;
  cfg.cy = s.cy;
  memcpy(cfg.bound_min, s.bmin, sizeof s.bmin);
  memcpy(cfg.bound_max, s.bmax, sizeof s.bmax);
  /* Small enough for a quick run under valgrind. */
  cfg.voxel = 0.04f;
  cfg.hash_log2_table_size = 14;
  cfg.tsdf_resolution = 64;
  cfg.far = 6.0f;
  cfg.init_iterations = (uint32_t)atoi(argv[3]);
  cfg.init_rays = 768;
  cfg.mapping_rays = 768;
  cfg.tracking_rays = 512;
  cfg.keyframe_capacity = 20000;
  cfg.max_keyframes = 16;
  if (quick) {
    cfg.hash_log2_table_size = 10;
    cfg.tsdf_resolution = 16;
    cfg.init_rays = 64;
    cfg.mapping_rays = 64;
    cfg.mapping_iterations = 2;
    cfg.tracking_rays = 32;
    cfg.tracking_iterations = 2;
    cfg.keyframe_every = 2;
  }

  check_errors_without_memory(&cfg);

  size_t need = qqslam_required_bytes(&cfg);
  CHECK(need > 0, "valid configuration refused");
  printf("required bytes: %zu (%.1f KiB)\n", need, need / 1024.0);
  /* One byte more, so the block can start misaligned. */
  unsigned char *mem = malloc(need + 1);
  qqslam *h = NULL;
  CHECK_CODE(qqslam_create(&cfg, mem + 1, need - 1, &h), QQSLAM_ERR_MEMORY);
  CHECK_CODE(qqslam_create(&cfg, mem + 1, need, &h), QQSLAM_OK);
  if (!h) {
    free(mem);
    release(&s);
    return 1;
  }

  check_handle_errors(h, &s);

  CHECK_CODE(qqslam_set_first_pose(h, &s.gt[0]), QQSLAM_OK);
  double se = 0.0;
  int keyframes = 0;
  for (uint32_t i = 0; i < frames; i++) {
    qqslam_frame_info info;
    qqslam_pose p;
    /* The fixture is 30 Hz: its interval keeps the configured tracking. */
    if (i > 0)
      CHECK_CODE(qqslam_set_frame_interval(h, 1.0f / 30.0f), QQSLAM_OK);
    CHECK_CODE(qqslam_push_frame_u16(h, s.rgb + i * 3 * px, 3 * px,
                                     s.depth + i * px, px, s.depth_scale,
                                     &info),
               QQSLAM_OK);
    CHECK_CODE(qqslam_get_pose(h, &p), QQSLAM_OK);
    CHECK(info.index == i, "frame index %u", info.index);
    CHECK(!info.fell_back, "frame %u: tracking diverged", i);
    keyframes += info.keyframe >= 0;
    double e2 = 0.0;
    for (int d = 0; d < 3; d++) {
      double e = p.translation[d] - s.gt[i].translation[d];
      e2 += e * e;
    }
    se += e2;
    printf("frame %2u  error %6.2f cm  loss %.5f%s\n", i, 100.0 * sqrt(e2),
           info.tracking_loss, info.keyframe >= 0 ? "  keyframe" : "");
  }
  double rmse = sqrt(se / (frames ? frames : 1));
  printf("translational RMSE over %u frames: %.2f cm (bound %.2f cm), %d keyframes\n",
         frames, 100.0 * rmse, 100.0 * bound, keyframes);
  CHECK(rmse < bound, "RMSE %.4f m >= %.4f m", rmse, bound);
  CHECK_CODE(qqslam_set_first_pose(h, &s.gt[0]), QQSLAM_ERR_STATE);

  /* The pose as a matrix agrees with the quaternion form. */
  float m[16];
  qqslam_pose p;
  CHECK_CODE(qqslam_get_pose_matrix(h, m, 16), QQSLAM_OK);
  CHECK_CODE(qqslam_get_pose(h, &p), QQSLAM_OK);
  CHECK(fabsf(m[3] - p.translation[0]) < 1e-6f && fabsf(m[15] - 1.0f) < 1e-6f,
        "matrix translation %f vs %f", m[3], p.translation[0]);

  /* SDF along the ray through the centre pixel of frame 0: positive (free
   * space) at the camera, about zero at the observed surface. */
  const qqslam_pose *g = &s.gt[0];
  uint32_t u = s.width / 2, v = s.height / 2;
  float z = s.depth[v * s.width + u] / s.depth_scale;
  float ray[3] = {(u - s.cx) / s.fx, (v - s.cy) / s.fy, 1.0f}, dir[3];
  rotate(g->rotation, ray, dir);
  float dists[4] = {0.3f, 0.5f * z, z - 0.1f, z};
  float pts[12], sdf[4], rgb[12];
  for (int k = 0; k < 4; k++)
    for (int d = 0; d < 3; d++)
      pts[3 * k + d] = g->translation[d] + dists[k] * dir[d];
  CHECK(z > 0.0f, "centre pixel has no depth");
  CHECK_CODE(qqslam_query(h, pts, 4, sdf, rgb), QQSLAM_OK);
  for (int k = 0; k < 4; k++)
    printf("sdf at %.2f m along the centre ray (surface at %.2f m): %+.3f, rgb %.2f %.2f %.2f\n",
           dists[k], z, sdf[k], rgb[3 * k], rgb[3 * k + 1], rgb[3 * k + 2]);
  /* The quick sizes train the map too little for its shape to be checked. */
  if (!quick) {
    CHECK(sdf[0] > 0.5f, "free space near the camera: %f", sdf[0]);
    CHECK(fabsf(sdf[3]) < 0.5f, "surface: %f", sdf[3]);
    CHECK(sdf[2] > sdf[3], "SDF does not decrease towards the surface");
  }
  for (int k = 0; k < 4; k++)
    CHECK(isfinite(sdf[k]), "non-finite SDF %f", sdf[k]);
  for (int k = 0; k < 12; k++)
    CHECK(rgb[k] >= 0.0f && rgb[k] <= 1.0f, "colour %f", rgb[k]);
  /* Far outside the bound is still a valid query. */
  float far_pt[3] = {100.0f, -100.0f, 50.0f};
  CHECK_CODE(qqslam_query(h, far_pt, 1, sdf, NULL), QQSLAM_OK);
  CHECK(isfinite(sdf[0]), "non-finite SDF outside the bound");
  CHECK_CODE(qqslam_last_error(h), QQSLAM_ERR_STATE);

  /* Map save -> load into a fresh system: the same SDF bit for bit; a
   * corrupted or truncated map is refused and leaves the map unchanged. */
  {
    size_t map_len = qqslam_map_bytes(h), written = 0;
    CHECK(map_len > 0, "empty map");
    unsigned char *map = malloc(map_len);
    CHECK_CODE(qqslam_save_map(h, map, map_len - 1, &written), QQSLAM_ERR_SIZE);
    CHECK_CODE(qqslam_save_map(h, NULL, map_len, &written), QQSLAM_ERR_NULL);
    CHECK_CODE(qqslam_save_map(h, map, map_len, &written), QQSLAM_OK);
    CHECK(written == map_len, "wrote %zu of %zu bytes", written, map_len);
    unsigned char *mem3 = malloc(need);
    qqslam *h3 = NULL;
    float sdf_fresh[4], sdf_loaded[4];
    CHECK_CODE(qqslam_create(&cfg, mem3, need, &h3), QQSLAM_OK);
    CHECK_CODE(qqslam_query(h3, pts, 4, sdf_fresh, NULL), QQSLAM_OK);
    CHECK_CODE(qqslam_load_map(h3, map, map_len - 1), QQSLAM_ERR_MAP);
    map[map_len / 2] ^= 0x10;
    CHECK_CODE(qqslam_load_map(h3, map, map_len), QQSLAM_ERR_MAP);
    CHECK_CODE(qqslam_query(h3, pts, 4, sdf_loaded, NULL), QQSLAM_OK);
    CHECK(memcmp(sdf_fresh, sdf_loaded, sizeof sdf_fresh) == 0,
          "a refused map changed the model");
    map[map_len / 2] ^= 0x10;
    CHECK_CODE(qqslam_load_map(h3, map, map_len), QQSLAM_OK);
    CHECK_CODE(qqslam_query(h3, pts, 4, sdf_loaded, NULL), QQSLAM_OK);
    CHECK_CODE(qqslam_query(h, pts, 4, sdf, NULL), QQSLAM_OK);
    CHECK(memcmp(sdf, sdf_loaded, sizeof sdf) == 0,
          "restored map answers differently: %f vs %f", sdf_loaded[0], sdf[0]);
    printf("map: %zu bytes, saved and restored bit-exactly\n", map_len);
    free(mem3);
    free(map);
  }

  /* u16 depth needs its conversion buffer: without it, only float depth. */
  cfg.depth_u16 = 0;
  size_t need_f32 = qqslam_required_bytes(&cfg);
  CHECK(need_f32 + px * sizeof(float) <= need, "no saving without u16 depth");
  unsigned char *mem2 = malloc(need_f32);
  qqslam *h2 = NULL;
  CHECK_CODE(qqslam_create(&cfg, mem2, need_f32, &h2), QQSLAM_OK);
  CHECK_CODE(qqslam_push_frame_u16(h2, s.rgb, 3 * px, s.depth, px,
                                   s.depth_scale, NULL),
             QQSLAM_ERR_STATE);
  free(mem2);

  free(mem);
  release(&s);
  if (failures) {
    fprintf(stderr, "%d check(s) failed\n", failures);
    return 1;
  }
  printf("all C ABI checks passed\n");
  return 0;
}
