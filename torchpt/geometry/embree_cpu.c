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

struct __attribute__((aligned(16))) RTCRay {
    float org_x, org_y, org_z, tnear;
    float dir_x, dir_y, dir_z, time;
    float tfar;
    unsigned int mask, id, flags;
};
struct __attribute__((aligned(16))) RTCHit {
    float Ng_x, Ng_y, Ng_z, u, v;
    unsigned int primID, geomID, instID[1];
    unsigned int room[4];
};
struct __attribute__((aligned(16))) RTCRayHit {
    struct RTCRay ray;
    struct RTCHit hit;
};
void rtcIntersect1(RTCScene scene, struct RTCRayHit *rayhit, void *args);
void rtcOccluded1(RTCScene scene, struct RTCRay *ray, void *args);

typedef struct {
    RTCDevice device;
    RTCScene scene;
} Triangles;

/* A committed scene of T triangles (vertices (T, 3, 3) float32), or NULL with the
 * device's error code in *error (-1: the device could not be created). threads: the
 * build's worker threads (0: Embree's default). Robust traversal: a ray through the edge
 * two triangles share hits one of them, so that closed rooms stay closed. */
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

static inline void load_ray(struct RTCRay *r, const float *o, const float *d, int64_t i, float tfar) {
    r->org_x = o[3 * i];
    r->org_y = o[3 * i + 1];
    r->org_z = o[3 * i + 2];
    r->tnear = 0.0f;
    r->dir_x = d[3 * i];
    r->dir_y = d[3 * i + 1];
    r->dir_z = d[3 * i + 2];
    r->time = 0.0f;
    r->tfar = tfar;
    r->mask = 0xFFFFFFFFu;
    r->id = 0;
    r->flags = 0;
}

int tri_closest(void *handle, int64_t r0, int64_t r1, const float *o, const float *d, float *t, int64_t *prim,
                float *bary) {
    RTCScene scene = ((Triangles *)handle)->scene;
    struct RTCRayHit rh;
    for (int64_t i = r0; i < r1; ++i) {
        load_ray(&rh.ray, o, d, i, INFINITY);
        rh.hit.geomID = (unsigned int)RTC_INVALID_GEOMETRY_ID;
        rh.hit.primID = (unsigned int)RTC_INVALID_GEOMETRY_ID;
        rtcIntersect1(scene, &rh, NULL);
        const int hit = rh.hit.geomID != (unsigned int)RTC_INVALID_GEOMETRY_ID;
        t[i] = hit ? rh.ray.tfar : INFINITY;
        prim[i] = hit ? (int64_t)rh.hit.primID : -1;
        bary[2 * i] = hit ? rh.hit.u : 0.0f;
        bary[2 * i + 1] = hit ? rh.hit.v : 0.0f;
    }
    return 0;
}

/* Embree accepts a hit at t <= tfar and torchpt's shadow test is strict (t < t_max), so
 * the ray ends at the float just below t_max; a t_max that is not a number tests the
 * whole ray. Embree marks an occluded ray with tfar = -inf (a ray whose t_max is
 * negative is inactive and keeps its tfar). */
int tri_occluded(void *handle, int64_t r0, int64_t r1, const float *o, const float *d, const float *t_max,
                 uint8_t *hit) {
    RTCScene scene = ((Triangles *)handle)->scene;
    struct RTCRay ray;
    for (int64_t i = r0; i < r1; ++i) {
        float tm = nextafterf(t_max[i], 0.0f);
        if (!isfinite(tm)) tm = 3e38f;
        load_ray(&ray, o, d, i, tm);
        rtcOccluded1(scene, &ray, NULL);
        hit[i] = ray.tfar == -INFINITY;
    }
    return 0;
}
