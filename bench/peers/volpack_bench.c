/*
 * volpack_bench: times VolPack's preclassified shear-warp renderer on the
 * case of `paravol bench render` (capsid 256^3 -> 256^2, opacity 0.01 per
 * voxel, Phong shading, orthographic orbit about y), for bench/peers/run.sh.
 *
 * The volume is classified once (vpClassifyVolume builds the run-length
 * encoded copies along all three axes); each frame then sets the view,
 * recomputes the shading lookup table for it (vpShadeTable: the lights stay
 * fixed to the camera while the volume turns) and renders
 * (vpRenderClassifiedVolume). Both calls are inside the timed frame.
 * VolPack is single-threaded.
 *
 * Build: cc -O2 -o volpack_bench volpack_bench.c -lvolpack -lm
 * Usage: volpack_bench RAW NX NY NZ [--image N] [--frames N] [--warmup N]
 *          [--start DEG] [--step DEG] [--elevation DEG] [--alpha A] [--png FILE]
 * RAW holds NX*NY*NZ unsigned bytes, x fastest. Prints one JSON object.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <volpack.h>

typedef struct {
    short normal;           /* encoded surface normal (shading field 0) */
    unsigned char density;  /* scalar value (shading field 1, classified on) */
    unsigned char gradient; /* gradient magnitude (computed, not used) */
} Voxel;

#define NORMAL_FIELD 0
#define DENSITY_FIELD 1
#define GRADIENT_FIELD 2
#define N_MATERIALS 2
#define N_LIGHTS 3

/* paravol's Shading::default (common/src/render/kernel.rs). */
static const double AMBIENT = 0.25, DIFFUSE = 0.6, SPECULAR = 0.3, SHININESS = 16.0;
/* Camera-space light directions (x right, y up, z towards the viewer). */
static const double LIGHTS[N_LIGHTS][3] = {{0.0, 0.0, 1.0}, {-0.6, 0.6, 0.5}, {0.7, 0.2, 0.4}};
/* paravol's seed_tf(0.01, [0.6, 0.8, 1.0]) (src/cmd/bench.rs). */
static const double BASE_RGB[3] = {0.6, 0.8, 1.0};
static int OPACITY_X[] = {0, 40, 128, 255};
static float OPACITY_Y[] = {0.0f, 0.0f, 0.01f, 0.01f}; /* --alpha sets the last two */

static float color_table[VP_NORM_MAX + 1][N_MATERIALS][3];
static float weight_table[VP_SCALAR_MAX + 1][N_MATERIALS];
static float opacity_table[VP_SCALAR_MAX + 1];

static void check(vpContext *vpc, vpResult r, const char *what) {
    if (r != VP_OK) {
        fprintf(stderr, "volpack_bench: %s: %s\n", what, vpGetErrorString(vpGetError(vpc)));
        exit(1);
    }
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec / 1e6;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* The q-quantile of sorted v by nearest rank, the rule of paravol's
 * Spread::of (src/cmd/render.rs): v[round((n - 1) q)]. */
static double quantile(const double *v, int n, double q) {
    return v[(int)floor((n - 1) * q + 0.5)];
}

/* ---- A minimal PNG writer: stored (uncompressed) deflate blocks. ---- */

static uint32_t crc_table[256];

static void crc_init(void) {
    for (uint32_t n = 0; n < 256; n++) {
        uint32_t c = n;
        for (int k = 0; k < 8; k++) c = (c & 1) ? 0xedb88320u ^ (c >> 1) : c >> 1;
        crc_table[n] = c;
    }
}

static uint32_t crc_update(uint32_t c, const unsigned char *b, size_t n) {
    for (size_t i = 0; i < n; i++) c = crc_table[(c ^ b[i]) & 0xff] ^ (c >> 8);
    return c;
}

static void put_u32(unsigned char *p, uint32_t v) {
    p[0] = v >> 24; p[1] = v >> 16; p[2] = v >> 8; p[3] = v;
}

static void write_chunk(FILE *f, const char *type, const unsigned char *data, uint32_t len) {
    unsigned char head[8];
    put_u32(head, len);
    memcpy(head + 4, type, 4);
    fwrite(head, 1, 8, f);
    if (len) fwrite(data, 1, len, f);
    uint32_t c = crc_update(0xffffffffu, (const unsigned char *)type, 4);
    c = crc_update(c, data, len) ^ 0xffffffffu;
    unsigned char tail[4];
    put_u32(tail, c);
    fwrite(tail, 1, 4, f);
}

/* Writes an RGB image whose row 0 is the top row. */
static void write_png(const char *path, const unsigned char *rgb, int w, int h) {
    crc_init();
    size_t row = 1 + (size_t)w * 3, raw_len = row * h;
    unsigned char *raw = malloc(raw_len);
    for (int y = 0; y < h; y++) {
        raw[y * row] = 0; /* filter: none */
        memcpy(raw + y * row + 1, rgb + (size_t)y * w * 3, (size_t)w * 3);
    }
    size_t n_blocks = (raw_len + 65534) / 65535;
    size_t z_len = 2 + raw_len + 5 * n_blocks + 4;
    unsigned char *z = malloc(z_len), *p = z;
    *p++ = 0x78; *p++ = 0x01;
    uint32_t a = 1, b = 0;
    for (size_t off = 0; off < raw_len; off += 65535) {
        size_t n = raw_len - off < 65535 ? raw_len - off : 65535;
        *p++ = off + n == raw_len; /* BFINAL on the last block, BTYPE 00 */
        *p++ = n & 0xff; *p++ = n >> 8;
        *p++ = ~n & 0xff; *p++ = (~n >> 8) & 0xff;
        memcpy(p, raw + off, n);
        p += n;
    }
    for (size_t i = 0; i < raw_len; i++) {
        a = (a + raw[i]) % 65521;
        b = (b + a) % 65521;
    }
    put_u32(p, (b << 16) | a);
    FILE *f = fopen(path, "wb");
    if (!f) { perror(path); exit(1); }
    static const unsigned char sig[8] = {137, 80, 78, 71, 13, 10, 26, 10};
    fwrite(sig, 1, 8, f);
    unsigned char ihdr[13];
    put_u32(ihdr, w); put_u32(ihdr + 4, h);
    ihdr[8] = 8; ihdr[9] = 2; ihdr[10] = 0; ihdr[11] = 0; ihdr[12] = 0;
    write_chunk(f, "IHDR", ihdr, 13);
    write_chunk(f, "IDAT", z, (uint32_t)z_len);
    write_chunk(f, "IEND", NULL, 0);
    fclose(f);
    free(raw);
    free(z);
}

/* ---- The benchmark. ---- */

/* Model matrix for orbit angle `deg`: the eye at (sin a cos e, sin e,
 * cos a cos e), looking at the centre with y up, as paravol's ViewPath::Orbit
 * places it, brought to VolPack's eye space (viewer on +z). */
static void set_view(vpContext *vpc, double deg, double elevation) {
    check(vpc, vpCurrentMatrix(vpc, VP_MODEL), "vpCurrentMatrix");
    check(vpc, vpIdentityMatrix(vpc), "vpIdentityMatrix");
    check(vpc, vpSeti(vpc, VP_CONCAT_MODE, VP_CONCAT_LEFT), "concat mode");
    check(vpc, vpRotate(vpc, VP_Y_AXIS, deg), "vpRotate y");
    check(vpc, vpRotate(vpc, VP_X_AXIS, -elevation), "vpRotate x");
}

int main(int argc, char **argv) {
    if (argc < 5) {
        fprintf(stderr, "usage: %s RAW NX NY NZ [--image N] [--frames N] [--warmup N] "
                        "[--start DEG] [--step DEG] [--elevation DEG] [--alpha A] [--png FILE]\n", argv[0]);
        return 2;
    }
    const char *raw_path = argv[1];
    int nx = atoi(argv[2]), ny = atoi(argv[3]), nz = atoi(argv[4]);
    int image = 256, frames = 24, warmup = 3;
    double start = 0.0, step = 1.0, elevation = 20.0;
    const char *png = NULL;
    for (int i = 5; i + 1 < argc; i += 2) {
        if (!strcmp(argv[i], "--image")) image = atoi(argv[i + 1]);
        else if (!strcmp(argv[i], "--frames")) frames = atoi(argv[i + 1]);
        else if (!strcmp(argv[i], "--warmup")) warmup = atoi(argv[i + 1]);
        else if (!strcmp(argv[i], "--start")) start = atof(argv[i + 1]);
        else if (!strcmp(argv[i], "--step")) step = atof(argv[i + 1]);
        else if (!strcmp(argv[i], "--elevation")) elevation = atof(argv[i + 1]);
        else if (!strcmp(argv[i], "--alpha")) OPACITY_Y[2] = OPACITY_Y[3] = (float)atof(argv[i + 1]);
        else if (!strcmp(argv[i], "--png")) png = argv[i + 1];
        else { fprintf(stderr, "volpack_bench: unknown option %s\n", argv[i]); return 2; }
    }
    if (nx <= 0 || ny <= 0 || nz <= 0 || image <= 0 || frames < 1 || warmup < 0) {
        fprintf(stderr, "volpack_bench: bad dims, image or frame counts\n");
        return 2;
    }

    size_t n_voxels = (size_t)nx * ny * nz;
    unsigned char *density = malloc(n_voxels);
    FILE *f = fopen(raw_path, "rb");
    if (!f || fread(density, 1, n_voxels, f) != n_voxels) {
        fprintf(stderr, "volpack_bench: cannot read %zu bytes from %s\n", n_voxels, raw_path);
        return 1;
    }
    fclose(f);

    vpContext *vpc = vpCreateContext();
    Voxel *dummy = NULL;
    check(vpc, vpSetVolumeSize(vpc, nx, ny, nz), "vpSetVolumeSize");
    check(vpc, vpSetVoxelSize(vpc, sizeof(Voxel), 3, 2, 1), "vpSetVoxelSize");
    check(vpc, vpSetVoxelField(vpc, NORMAL_FIELD, sizeof(short), vpFieldOffset(dummy, normal),
                               VP_NORM_MAX), "normal field");
    check(vpc, vpSetVoxelField(vpc, DENSITY_FIELD, sizeof(unsigned char),
                               vpFieldOffset(dummy, density), VP_SCALAR_MAX), "density field");
    check(vpc, vpSetVoxelField(vpc, GRADIENT_FIELD, sizeof(unsigned char),
                               vpFieldOffset(dummy, gradient), VP_GRAD_MAX), "gradient field");
    Voxel *voxels = malloc(n_voxels * sizeof(Voxel));
    check(vpc, vpSetRawVoxels(vpc, voxels, (int)(n_voxels * sizeof(Voxel)), sizeof(Voxel),
                              nx * sizeof(Voxel), (size_t)nx * ny * sizeof(Voxel)),
          "vpSetRawVoxels");
    double t0 = now_ms();
    check(vpc, vpVolumeNormals(vpc, density, (int)n_voxels, DENSITY_FIELD, GRADIENT_FIELD,
                               NORMAL_FIELD), "vpVolumeNormals");
    double normals_ms = now_ms() - t0;

    /* Classification: opacity from the scalar alone, the seed's ramp. */
    vpRamp(opacity_table, sizeof(float), 4, OPACITY_X, OPACITY_Y);
    check(vpc, vpSetClassifierTable(vpc, 0, DENSITY_FIELD, opacity_table, sizeof(opacity_table)),
          "vpSetClassifierTable");
    /* Voxels at or below this opacity are skipped by the run-length
     * encoding; it only drops the first sliver of the ramp above 40. */
    check(vpc, vpSetd(vpc, VP_MIN_VOXEL_OPACITY, 1e-4), "min voxel opacity");
    t0 = now_ms();
    check(vpc, vpClassifyVolume(vpc), "vpClassifyVolume");
    double classify_ms = now_ms() - t0;

    /* Colour ramp 0.5 c .. c by value as two materials: material 0 with
     * weight 1 and material 1 with weight v / 255, each of colour c / 2, so
     * colour = c (1 + v/255) / 2 times (ambient + diffuse), plus white
     * specular carried by material 0 alone. Two-sided, as paravol's. */
    for (int v = 0; v <= VP_SCALAR_MAX; v++) {
        weight_table[v][0] = 1.0f;
        weight_table[v][1] = v / 255.0f;
    }
    check(vpc, vpSetLookupShader(vpc, 3, N_MATERIALS, NORMAL_FIELD, &color_table[0][0][0],
                                 sizeof(color_table), DENSITY_FIELD, &weight_table[0][0],
                                 sizeof(weight_table)), "vpSetLookupShader");
    for (int m = 0; m < N_MATERIALS; m++) {
        double h[3] = {BASE_RGB[0] * 0.5, BASE_RGB[1] * 0.5, BASE_RGB[2] * 0.5};
        double s = m == 0 ? SPECULAR : 0.0;
        check(vpc, vpSetMaterial(vpc, VP_MATERIAL0 + m, VP_AMBIENT, VP_BOTH_SIDES,
                                 AMBIENT * h[0], AMBIENT * h[1], AMBIENT * h[2]), "ambient");
        check(vpc, vpSetMaterial(vpc, VP_MATERIAL0 + m, VP_DIFFUSE, VP_BOTH_SIDES,
                                 DIFFUSE * h[0], DIFFUSE * h[1], DIFFUSE * h[2]), "diffuse");
        check(vpc, vpSetMaterial(vpc, VP_MATERIAL0 + m, VP_SPECULAR, VP_BOTH_SIDES, s, s, s),
              "specular");
        check(vpc, vpSetMaterial(vpc, VP_MATERIAL0 + m, VP_SHINYNESS, VP_BOTH_SIDES, SHININESS,
                                 0.0, 0.0), "shininess");
    }
    /* Lights are set with identity model and view matrices, so they live
     * in eye space and stay fixed to the camera. */
    check(vpc, vpCurrentMatrix(vpc, VP_MODEL), "vpCurrentMatrix");
    check(vpc, vpIdentityMatrix(vpc), "vpIdentityMatrix");
    for (int l = 0; l < N_LIGHTS; l++) {
        const double *d = LIGHTS[l];
        double len = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        check(vpc, vpSetLight(vpc, VP_LIGHT0 + l, VP_DIRECTION, d[0] / len, d[1] / len,
                              d[2] / len), "light direction");
        check(vpc, vpSetLight(vpc, VP_LIGHT0 + l, VP_COLOR, 1.0, 1.0, 1.0), "light colour");
        check(vpc, vpEnable(vpc, VP_LIGHT0 + l, 1), "enable light");
    }
    check(vpc, vpEnable(vpc, VP_LIGHT_BOTH_SIDES, 1), "two-sided lights");

    /* VolPack scales the volume's longest side to 1: a window of width 1
     * shows one volume side, so an image of the volume's side in pixels
     * has one pixel per voxel, as paravol's bench (zoom 1.02). */
    check(vpc, vpCurrentMatrix(vpc, VP_PROJECT), "vpCurrentMatrix");
    check(vpc, vpIdentityMatrix(vpc), "vpIdentityMatrix");
    check(vpc, vpWindow(vpc, VP_PARALLEL, -0.5, 0.5, -0.5, 0.5, -0.5, 0.5), "vpWindow");
    unsigned char *pixels = malloc((size_t)image * image * 3);
    check(vpc, vpSetImage(vpc, pixels, image, image, image * 3, VP_RGB), "vpSetImage");
    /* paravol's default early termination. */
    check(vpc, vpSetd(vpc, VP_MAX_RAY_OPACITY, 0.99), "max ray opacity");

    double *times = malloc(sizeof(double) * frames);
    for (int i = 0; i < warmup + frames; i++) {
        /* Warm-up frames repeat the first views; measured frames walk the orbit. */
        int k = i < warmup ? i : i - warmup;
        double a = now_ms();
        set_view(vpc, start + step * k, elevation);
        check(vpc, vpShadeTable(vpc), "vpShadeTable");
        check(vpc, vpRenderClassifiedVolume(vpc), "vpRenderClassifiedVolume");
        double ms = now_ms() - a;
        if (i >= warmup) times[k] = ms;
        if (i == warmup && png) {
            /* VolPack's row 0 is the bottom of the view: flip for PNG. */
            unsigned char *top = malloc((size_t)image * image * 3);
            for (int y = 0; y < image; y++)
                memcpy(top + (size_t)y * image * 3, pixels + (size_t)(image - 1 - y) * image * 3,
                       (size_t)image * 3);
            write_png(png, top, image, image);
            free(top);
        }
    }
    qsort(times, frames, sizeof(double), cmp_double);
    printf("{\"renderer\": \"volpack\", \"method\": \"shear-warp, preclassified "
           "(vpClassifyVolume once; vpShadeTable + vpRenderClassifiedVolume per frame)\", "
           "\"threads\": 1, \"image\": %d, \"dims\": [%d, %d, %d], \"frames\": %d, "
           "\"warmup\": %d, \"ms_per_frame\": {\"median\": %.3f, \"p10\": %.3f, \"p90\": %.3f, "
           "\"min\": %.3f, \"max\": %.3f}, \"normals_ms\": %.1f, \"classify_ms\": %.1f, "
           "\"png\": %s%s%s}\n",
           image, nx, ny, nz, frames, warmup, quantile(times, frames, 0.5),
           quantile(times, frames, 0.1), quantile(times, frames, 0.9), times[0],
           times[frames - 1], normals_ms, classify_ms, png ? "\"" : "", png ? png : "null",
           png ? "\"" : "");
    vpDestroyContext(vpc);
    return 0;
}
