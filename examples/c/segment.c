/* One frame from raw camera buffers to a mask file, through otdrive's C ABI.
 *
 *   segment WEIGHTS WIDTH HEIGHT FX FY CX CY COLOR.bgr STRIDE DEPTH.u16 OUT.pgm
 *
 * COLOR.bgr: HEIGHT rows of STRIDE bytes, BGR8 pixels first in each row (as a camera
 * driver hands them over). DEPTH.u16: HEIGHT x WIDTH little-endian uint16 in 1/256 m
 * (ORFD's unit), 0 where unknown. OUT.pgm: the traversable decision, mono8 (255 or 0).
 */
#include <stdio.h>
#include <stdlib.h>

#include "otdrive.h"

/* Reads the whole file at `path` into a new buffer of `*len` bytes; NULL on failure. */
static unsigned char *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        return NULL;
    }
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    unsigned char *buf = n > 0 ? malloc((size_t)n) : NULL;
    if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
        free(buf);
        buf = NULL;
    }
    fclose(f);
    *len = buf ? (size_t)n : 0;
    return buf;
}

static int fail(const char *what, OtdriveStatus s) {
    fprintf(stderr, "%s failed (status %d): %s\n", what, (int)s, otdrive_last_error());
    return 1;
}

int main(int argc, char **argv) {
    if (argc != 12) {
        fprintf(stderr, "usage: %s WEIGHTS WIDTH HEIGHT FX FY CX CY COLOR STRIDE DEPTH OUT\n", argv[0]);
        return 2;
    }
    OtdriveOptions opt = {0};
    opt.width = (uint32_t)atoi(argv[2]);
    opt.height = (uint32_t)atoi(argv[3]);
    opt.normals = OTDRIVE_NORMALS_DEPTH;
    opt.fx = (float)atof(argv[4]);
    opt.fy = (float)atof(argv[5]);
    opt.cx = (float)atof(argv[6]);
    opt.cy = (float)atof(argv[7]);
    opt.d2nt = OTDRIVE_D2NT_V3;
    opt.adapter = NULL;

    size_t color_len = 0, depth_len = 0;
    unsigned char *color = read_file(argv[8], &color_len);
    unsigned char *depth = read_file(argv[10], &depth_len);
    if (!color || !depth) {
        fprintf(stderr, "cannot read %s or %s\n", argv[8], argv[10]);
        return 1;
    }
    printf("otdrive %s\n", otdrive_version());

    OtdriveEngine *engine = NULL;
    OtdriveStatus s = otdrive_engine_create(argv[1], &opt, &engine);
    if (s != OTDRIVE_STATUS_OK) {
        return fail("otdrive_engine_create", s);
    }
    OtdriveInfo info;
    otdrive_engine_info(engine, &info);
    printf("adapter: %s, %ux%u\n", info.adapter, info.width, info.height);

    OtdriveFrame frame = {0};
    frame.width = opt.width;
    frame.height = opt.height;
    frame.color = color;
    frame.color_stride = (size_t)atol(argv[9]);
    frame.color_format = OTDRIVE_PIXEL_FORMAT_BGR8;
    frame.depth = depth;
    frame.depth_stride = opt.width;
    frame.depth_format = OTDRIVE_DEPTH_FORMAT_U16_ORFD;
    s = otdrive_engine_segment(engine, &frame);
    if (s != OTDRIVE_STATUS_OK) {
        return fail("otdrive_engine_segment", s);
    }

    size_t n = (size_t)opt.width * opt.height;
    unsigned char *mask = malloc(n);
    s = otdrive_result_mask(engine, mask, n);
    if (s != OTDRIVE_STATUS_OK) {
        return fail("otdrive_result_mask", s);
    }
    size_t traversable = 0;
    for (size_t i = 0; i < n; i++) {
        traversable += mask[i] == 255;
    }
    printf("traversable: %zu of %zu pixels\n", traversable, n);

    FILE *out = fopen(argv[11], "wb");
    if (!out) {
        fprintf(stderr, "cannot write %s\n", argv[11]);
        return 1;
    }
    fprintf(out, "P5\n%u %u\n255\n", opt.width, opt.height);
    fwrite(mask, 1, n, out);
    fclose(out);

    otdrive_engine_destroy(engine);
    free(mask);
    free(color);
    free(depth);
    return 0;
}
