/* Embree 4 triangle queries for the CPU tracer, for rays [r0, r1) of contiguous float32
 * arrays, written straight into the tracer's tensors:
 *
 *   tri_closest:   t (inf on a miss), prim (int64, -1 on a miss), bary (b1, b2; 0 on a miss)
 *   tri_occluded:  hit[i] = 1 if a triangle lies at a distance in [0, t_max[i]]
 *
 * Embree's (u, v) are the weights of corners 1 and 2, torchpt's (b1, b2). The library
 * is the user's libembree4 (the one the embreex wheel ships, or the system's); only the
 * few entry points below are declared here, with the layouts of embree4/rtcore_ray.h
 * (RTC_MAX_INSTANCE_LEVEL_COUNT = 1). The hit record has room beyond what this file
 * reads, so that a library built with instance arrays may write instPrimID too.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

typedef struct RTCDeviceTy *RTCDevice;
typedef struct RTCSceneTy *RTCScene;
typedef struct RTCGeometryTy *RTCGeometry;

enum { RTC_GEOMETRY_TYPE_TRIANGLE = 0, RTC_BUFFER_TYPE_INDEX = 0, RTC_BUFFER_TYPE_VERTEX = 1 };
enum { RTC_FORMAT_UINT3 = 0x5003, RTC_FORMAT_FLOAT3 = 0x9003 };
enum { RTC_INVALID_GEOMETRY_ID = -1, RTC_SCENE_FLAG_ROBUST = 1 << 2 };

RTCDevice rtcNewDevice(const char *config);
void rtcReleaseDevice(RTCDevice device);
int rtcGetDeviceError(RTCDevice device);
RTCScene rtcNewScene(RTCDevice device);
void rtcReleaseScene(RTCScene scene);
void rtcCommitScene(RTCScene scene);
void rtcSetSceneFlags(RTCScene scene, int flags);
RTCGeometry rtcNewGeometry(RTCDevice device, int type);
void *rtcSetNewGeometryBuffer(RTCGeometry geometry, int type, unsigned int slot, int format, size_t byteStride,
                              size_t itemCount);
void rtcCommitGeometry(RTCGeometry geometry);
unsigned int rtcAttachGeometry(RTCScene scene, RTCGeometry geometry);
void rtcReleaseGeometry(RTCGeometry geometry);

struct __attribute__((aligned(32))) RTCRayHit8 {
    float org_x[8], org_y[8], org_z[8], tnear[8];
    float dir_x[8], dir_y[8], dir_z[8], time[8];
    float tfar[8];
    unsigned int mask[8], id[8], flags[8];
    float Ng_x[8], Ng_y[8], Ng_z[8], u[8], v[8];
    unsigned int primID[8], geomID[8], instID[1][8];
    unsigned int room[4][8];  /* instPrimID, where the library was built with instance arrays */
};
void rtcIntersect8(const int *valid, RTCScene scene, struct RTCRayHit8 *rayhit, void *args);
/* rtcOccluded8 reads the ray half of the record (an RTCRay8) and writes tfar. */
void rtcOccluded8(const int *valid, RTCScene scene, struct RTCRayHit8 *ray, void *args);

typedef struct {
    RTCDevice device;
    RTCScene scene;
} Triangles;

static void load_packet(struct RTCRayHit8 *rh, int *valid, const float *o, const float *d, const float *t_max,
                        int64_t i0, int n);

/* A committed scene of T triangles (vertices (T, 3, 3) float32), or NULL with the
 * device's error code in *error (-1: the device could not be created; -2: the library
 * has no ray packets). threads: the build's worker threads (0: Embree's default).
 * Robust traversal: a ray through the edge two triangles share hits one of them, so
 * that closed rooms stay closed. */
void *tri_build(const float *vertices, int64_t T, int threads, int *error) {
    char config[64];
    snprintf(config, sizeof config, "threads=%d", threads > 0 ? threads : 0);
    *error = 0;
    RTCDevice device = rtcNewDevice(threads > 0 ? config : NULL);
    if (!device) {
        *error = -1;
        return NULL;
    }
    RTCScene scene = rtcNewScene(device);
    if (scene) rtcSetSceneFlags(scene, RTC_SCENE_FLAG_ROBUST);
    RTCGeometry g = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE);
    float *vb = g ? rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 12, (size_t)(3 * T)) : NULL;
    unsigned int *ib = g ? rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, (size_t)T) : NULL;
    if (scene && vb && ib) {
        for (int64_t i = 0; i < 9 * T; ++i) vb[i] = vertices[i];
        for (int64_t i = 0; i < 3 * T; ++i) ib[i] = (unsigned int)i;
        rtcCommitGeometry(g);
        rtcAttachGeometry(scene, g);
        rtcCommitScene(scene);
    }
    if (g) rtcReleaseGeometry(g);
    *error = rtcGetDeviceError(device);
    if (scene && vb && ib && !*error) {
        /* The queries take packets; a library built without them (EMBREE_RAY_PACKETS
         * off) would fail each one with an error and no hits, so find out here. */
        struct RTCRayHit8 probe;
        int __attribute__((aligned(32))) valid[8];
        const float origin[3] = {0.0f, 0.0f, 0.0f}, up[3] = {0.0f, 0.0f, 1.0f};
        load_packet(&probe, valid, origin, up, NULL, 0, 1);
        rtcIntersect8(valid, scene, &probe, NULL);
        if (rtcGetDeviceError(device)) *error = -2;
    }
    if (!scene || !vb || !ib || *error) {
        if (!*error) *error = -1;
        if (scene) rtcReleaseScene(scene);
        rtcReleaseDevice(device);
        return NULL;
    }
    Triangles *t = malloc(sizeof *t);
    if (!t) {
        rtcReleaseScene(scene);
        rtcReleaseDevice(device);
        *error = -1;
        return NULL;
    }
    t->device = device;
    t->scene = scene;
    return t;
}

void tri_release(void *handle) {
    Triangles *t = handle;
    if (!t) return;
    rtcReleaseScene(t->scene);
    rtcReleaseDevice(t->device);
    free(t);
}

/* Rays i0 ... i0 + n - 1 (n <= 8) into a packet; the lanes past n repeat ray i0 and are
 * masked off. tfar: t_max (NULL: the whole ray). Embree accepts a hit at t <= tfar and
 * torchpt's shadow test is strict (t < t_max), so the ray ends at the float just below
 * t_max; a t_max that is not a number tests the whole ray. */
static void load_packet(struct RTCRayHit8 *rh, int *valid, const float *o, const float *d, const float *t_max,
                        int64_t i0, int n) {
    for (int k = 0; k < 8; ++k) {
        const int64_t i = i0 + (k < n ? k : 0);
        float tfar = INFINITY;
        if (t_max) {
            tfar = nextafterf(t_max[i], 0.0f);
            if (!isfinite(tfar)) tfar = 3e38f;
        }
        valid[k] = k < n ? -1 : 0;
        rh->org_x[k] = o[3 * i];
        rh->org_y[k] = o[3 * i + 1];
        rh->org_z[k] = o[3 * i + 2];
        rh->tnear[k] = 0.0f;
        rh->dir_x[k] = d[3 * i];
        rh->dir_y[k] = d[3 * i + 1];
        rh->dir_z[k] = d[3 * i + 2];
        rh->time[k] = 0.0f;
        rh->tfar[k] = tfar;
        rh->mask[k] = 0xFFFFFFFFu;
        rh->id[k] = 0;
        rh->flags[k] = 0;
        rh->geomID[k] = (unsigned int)RTC_INVALID_GEOMETRY_ID;
        rh->primID[k] = (unsigned int)RTC_INVALID_GEOMETRY_ID;
    }
}

/* Both queries take packets of 8 consecutive rays (rtcIntersect8, rtcOccluded8): the same
 * answers, bit for bit, as one ray at a time, and faster on a render's rays: closest hits
 * 3-11 %, shadow rays (coherent, towards one light) 5-39 %. */
int tri_closest(void *handle, int64_t r0, int64_t r1, const float *o, const float *d, float *t, int64_t *prim,
                float *bary) {
    RTCScene scene = ((Triangles *)handle)->scene;
    struct RTCRayHit8 rh;
    int __attribute__((aligned(32))) valid[8];
    for (int64_t i0 = r0; i0 < r1; i0 += 8) {
        const int n = (int)(r1 - i0 < 8 ? r1 - i0 : 8);
        load_packet(&rh, valid, o, d, NULL, i0, n);
        rtcIntersect8(valid, scene, &rh, NULL);
        for (int k = 0; k < n; ++k) {
            const int64_t i = i0 + k;
            const int hit = rh.geomID[k] != (unsigned int)RTC_INVALID_GEOMETRY_ID;
            t[i] = hit ? rh.tfar[k] : INFINITY;
            prim[i] = hit ? (int64_t)rh.primID[k] : -1;
            bary[2 * i] = hit ? rh.u[k] : 0.0f;
            bary[2 * i + 1] = hit ? rh.v[k] : 0.0f;
        }
    }
    return 0;
}

/* Embree marks an occluded ray with tfar = -inf (a ray whose t_max is negative is
 * inactive and keeps its tfar). */
int tri_occluded(void *handle, int64_t r0, int64_t r1, const float *o, const float *d, const float *t_max,
                 uint8_t *hit) {
    RTCScene scene = ((Triangles *)handle)->scene;
    struct RTCRayHit8 rh;
    int __attribute__((aligned(32))) valid[8];
    for (int64_t i0 = r0; i0 < r1; i0 += 8) {
        const int n = (int)(r1 - i0 < 8 ? r1 - i0 : 8);
        load_packet(&rh, valid, o, d, t_max, i0, n);
        rtcOccluded8(valid, scene, &rh, NULL);
        for (int k = 0; k < n; ++k) hit[i0 + k] = rh.tfar[k] == -INFINITY;
    }
    return 0;
}
