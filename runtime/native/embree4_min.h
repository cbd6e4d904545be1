// embree4_min.h -- minimal, self-written declarations of the Embree 4.4 C API
// subset we use, for loading libembree4.so.4 with dlopen()/dlsym() at run time.
//
// NO Embree header is included and nothing links against Embree.
//
// Sources of every value/layout (transcribed, not copied):
//   RenderKit/embree include/embree4/rtcore_common.h   (RTCFormat, RTCBuildQuality, RTCBounds,
//        RTCFeatureFlags, RTCRayQueryFlags, RTCFilterFunctionNArguments, RTCRayQueryContext)
//   RenderKit/embree include/embree4/rtcore_ray.h      (RTCRay/RTCHit/RTCRayHit, 4/8/16 packets,
//        RTCRayN/RTCHitN accessor offsets)
//   RenderKit/embree include/embree4/rtcore_geometry.h (RTCGeometryType, RTCBoundsFunctionArguments,
//        RTCIntersectFunctionNArguments, RTCOccludedFunctionNArguments)
//   RenderKit/embree include/embree4/rtcore_scene.h    (RTCSceneFlags, RTCIntersectArguments,
//        RTCOccludedArguments, function signatures)
//   RenderKit/embree include/embree4/rtcore_buffer.h   (RTCBufferType)
//   RenderKit/embree include/embree4/rtcore_device.h   (RTCDeviceProperty, RTCError)
//   kernels/rtcore_config.h.in + CMake defaults: RTC_MAX_INSTANCE_LEVEL_COUNT (=1) and
//        RTC_GEOMETRY_INSTANCE_ARRAY (defined) -- the configuration of the official
//        embree-4.4.0.x86_64.linux release that the embreex wheel bundles.
//   The two configuration values are VERIFIED AT RUN TIME by emb_verify_abi() in
//   emb_loader.cpp (see REPORT.md), because they change struct layouts.
#pragma once
#include <stddef.h>
#include <stdint.h>
#include <sys/types.h>  // ssize_t

// ---- build configuration of the loaded library (verified at run time) ----
#ifndef EMB_MAX_INSTANCE_LEVEL_COUNT
#define EMB_MAX_INSTANCE_LEVEL_COUNT 1
#endif
#ifndef EMB_GEOMETRY_INSTANCE_ARRAY
#define EMB_GEOMETRY_INSTANCE_ARRAY 1
#endif
#define EMB_ALIGN(n) __attribute__((aligned(n)))

#define RTC_INVALID_GEOMETRY_ID ((unsigned int)-1)

extern "C" {

// ---------------- opaque handles ----------------
typedef struct RTCDeviceTy* RTCDevice;
typedef struct RTCSceneTy* RTCScene;
typedef struct RTCGeometryTy* RTCGeometry;
typedef struct RTCBufferTy* RTCBuffer;

// ---------------- enums (plain enums: 4 bytes, same as the real C/C++ header) ----------------
enum RTCFormat {
  RTC_FORMAT_UNDEFINED = 0,
  RTC_FORMAT_UCHAR = 0x1001,
  RTC_FORMAT_UINT = 0x5001, RTC_FORMAT_UINT2, RTC_FORMAT_UINT3, RTC_FORMAT_UINT4,
  RTC_FORMAT_INT = 0x6001,
  RTC_FORMAT_FLOAT = 0x9001, RTC_FORMAT_FLOAT2, RTC_FORMAT_FLOAT3, RTC_FORMAT_FLOAT4,
  RTC_FORMAT_FLOAT3X4_ROW_MAJOR = 0x9134,
  RTC_FORMAT_FLOAT4X4_ROW_MAJOR = 0x9144,
  RTC_FORMAT_FLOAT3X4_COLUMN_MAJOR = 0x9234,
  RTC_FORMAT_FLOAT4X4_COLUMN_MAJOR = 0x9244,
  RTC_FORMAT_GRID = 0xA001,
  RTC_FORMAT_QUATERNION_DECOMPOSITION = 0xB001,
};

enum RTCBuildQuality {
  RTC_BUILD_QUALITY_LOW = 0,
  RTC_BUILD_QUALITY_MEDIUM = 1,
  RTC_BUILD_QUALITY_HIGH = 2,
  RTC_BUILD_QUALITY_REFIT = 3,
};

enum RTCFeatureFlags {
  RTC_FEATURE_FLAG_NONE = 0,
  RTC_FEATURE_FLAG_MOTION_BLUR = 1 << 0,
  RTC_FEATURE_FLAG_TRIANGLE = 1 << 1,
  RTC_FEATURE_FLAG_QUAD = 1 << 2,
  RTC_FEATURE_FLAG_GRID = 1 << 3,
  RTC_FEATURE_FLAG_SUBDIVISION = 1 << 4,
  RTC_FEATURE_FLAG_INSTANCE = 1 << 23,
  RTC_FEATURE_FLAG_FILTER_FUNCTION_IN_ARGUMENTS = 1 << 24,
  RTC_FEATURE_FLAG_FILTER_FUNCTION_IN_GEOMETRY = 1 << 25,
  RTC_FEATURE_FLAG_USER_GEOMETRY_CALLBACK_IN_ARGUMENTS = 1 << 26,
  RTC_FEATURE_FLAG_USER_GEOMETRY_CALLBACK_IN_GEOMETRY = 1 << 27,
  RTC_FEATURE_FLAG_32_BIT_RAY_MASK = 1 << 28,
  RTC_FEATURE_FLAG_INSTANCE_ARRAY = 1 << 29,
  RTC_FEATURE_FLAG_ALL = 0xffffffff,
};

enum RTCRayQueryFlags {
  RTC_RAY_QUERY_FLAG_NONE = 0,
  RTC_RAY_QUERY_FLAG_INVOKE_ARGUMENT_FILTER = (1 << 1),
  RTC_RAY_QUERY_FLAG_INCOHERENT = (0 << 16),
  RTC_RAY_QUERY_FLAG_COHERENT = (1 << 16),
};

enum RTCGeometryType {
  RTC_GEOMETRY_TYPE_TRIANGLE = 0,
  RTC_GEOMETRY_TYPE_QUAD = 1,
  RTC_GEOMETRY_TYPE_GRID = 2,
  RTC_GEOMETRY_TYPE_SUBDIVISION = 8,
  RTC_GEOMETRY_TYPE_USER = 120,
  RTC_GEOMETRY_TYPE_INSTANCE = 121,
  RTC_GEOMETRY_TYPE_INSTANCE_ARRAY = 122,
};

enum RTCBufferType {
  RTC_BUFFER_TYPE_INDEX = 0,
  RTC_BUFFER_TYPE_VERTEX = 1,
  RTC_BUFFER_TYPE_VERTEX_ATTRIBUTE = 2,
  RTC_BUFFER_TYPE_NORMAL = 3,
  RTC_BUFFER_TYPE_TANGENT = 4,
  RTC_BUFFER_TYPE_NORMAL_DERIVATIVE = 5,
  RTC_BUFFER_TYPE_GRID = 8,
  RTC_BUFFER_TYPE_FACE = 16,
  RTC_BUFFER_TYPE_LEVEL = 17,
  RTC_BUFFER_TYPE_EDGE_CREASE_INDEX = 18,
  RTC_BUFFER_TYPE_EDGE_CREASE_WEIGHT = 19,
  RTC_BUFFER_TYPE_VERTEX_CREASE_INDEX = 20,
  RTC_BUFFER_TYPE_VERTEX_CREASE_WEIGHT = 21,
  RTC_BUFFER_TYPE_HOLE = 22,
  RTC_BUFFER_TYPE_TRANSFORM = 23,
  RTC_BUFFER_TYPE_FLAGS = 32,
};

enum RTCSceneFlags {
  RTC_SCENE_FLAG_NONE = 0,
  RTC_SCENE_FLAG_DYNAMIC = (1 << 0),
  RTC_SCENE_FLAG_COMPACT = (1 << 1),
  RTC_SCENE_FLAG_ROBUST = (1 << 2),
  RTC_SCENE_FLAG_FILTER_FUNCTION_IN_ARGUMENTS = (1 << 3),
  RTC_SCENE_FLAG_PREFETCH_USM_SHARED_ON_GPU = (1 << 4),
};

enum RTCDeviceProperty {
  RTC_DEVICE_PROPERTY_VERSION = 0,
  RTC_DEVICE_PROPERTY_VERSION_MAJOR = 1,
  RTC_DEVICE_PROPERTY_VERSION_MINOR = 2,
  RTC_DEVICE_PROPERTY_VERSION_PATCH = 3,
  RTC_DEVICE_PROPERTY_NATIVE_RAY4_SUPPORTED = 32,
  RTC_DEVICE_PROPERTY_NATIVE_RAY8_SUPPORTED = 33,
  RTC_DEVICE_PROPERTY_NATIVE_RAY16_SUPPORTED = 34,
  RTC_DEVICE_PROPERTY_BACKFACE_CULLING_SPHERES_ENABLED = 62,
  RTC_DEVICE_PROPERTY_BACKFACE_CULLING_CURVES_ENABLED = 63,
  RTC_DEVICE_PROPERTY_RAY_MASK_SUPPORTED = 64,
  RTC_DEVICE_PROPERTY_BACKFACE_CULLING_ENABLED = 65,
  RTC_DEVICE_PROPERTY_FILTER_FUNCTION_SUPPORTED = 66,
  RTC_DEVICE_PROPERTY_IGNORE_INVALID_RAYS_ENABLED = 67,
  RTC_DEVICE_PROPERTY_COMPACT_POLYS_ENABLED = 68,
  RTC_DEVICE_PROPERTY_TRIANGLE_GEOMETRY_SUPPORTED = 96,
  RTC_DEVICE_PROPERTY_QUAD_GEOMETRY_SUPPORTED = 97,
  RTC_DEVICE_PROPERTY_SUBDIVISION_GEOMETRY_SUPPORTED = 98,
  RTC_DEVICE_PROPERTY_CURVE_GEOMETRY_SUPPORTED = 99,
  RTC_DEVICE_PROPERTY_USER_GEOMETRY_SUPPORTED = 100,
  RTC_DEVICE_PROPERTY_POINT_GEOMETRY_SUPPORTED = 101,
  RTC_DEVICE_PROPERTY_TASKING_SYSTEM = 128,
  RTC_DEVICE_PROPERTY_JOIN_COMMIT_SUPPORTED = 129,
  RTC_DEVICE_PROPERTY_PARALLEL_COMMIT_SUPPORTED = 130,
  RTC_DEVICE_PROPERTY_CPU_DEVICE = 140,
  RTC_DEVICE_PROPERTY_SYCL_DEVICE = 141,
};

enum RTCError {
  RTC_ERROR_NONE = 0,
  RTC_ERROR_UNKNOWN = 1,
  RTC_ERROR_INVALID_ARGUMENT = 2,
  RTC_ERROR_INVALID_OPERATION = 3,
  RTC_ERROR_OUT_OF_MEMORY = 4,
  RTC_ERROR_UNSUPPORTED_CPU = 5,
  RTC_ERROR_CANCELLED = 6,
  RTC_ERROR_LEVEL_ZERO_RAYTRACING_SUPPORT_MISSING = 7,
};

// ---------------- plain structs ----------------
struct EMB_ALIGN(16) RTCBounds {
  float lower_x, lower_y, lower_z, align0;
  float upper_x, upper_y, upper_z, align1;
};

// Ray query context. Layout depends on the library's build config:
//   L = RTC_MAX_INSTANCE_LEVEL_COUNT; if L > 1 a leading instStackSize exists.
struct RTCRayQueryContext {
#if EMB_MAX_INSTANCE_LEVEL_COUNT > 1
  unsigned int instStackSize;
#endif
  unsigned int instID[EMB_MAX_INSTANCE_LEVEL_COUNT];
#if EMB_GEOMETRY_INSTANCE_ARRAY
  unsigned int instPrimID[EMB_MAX_INSTANCE_LEVEL_COUNT];
#endif
};

static inline void rtcInitRayQueryContext(RTCRayQueryContext* c) {
#if EMB_MAX_INSTANCE_LEVEL_COUNT > 1
  c->instStackSize = 0;
#endif
  for (unsigned l = 0; l < EMB_MAX_INSTANCE_LEVEL_COUNT; ++l) {
    c->instID[l] = RTC_INVALID_GEOMETRY_ID;
#if EMB_GEOMETRY_INSTANCE_ARRAY
    c->instPrimID[l] = RTC_INVALID_GEOMETRY_ID;
#endif
  }
}

struct EMB_ALIGN(16) RTCRay {
  float org_x, org_y, org_z, tnear;
  float dir_x, dir_y, dir_z, time;
  float tfar;
  unsigned int mask, id, flags;
};

struct EMB_ALIGN(16) RTCHit {
  float Ng_x, Ng_y, Ng_z;
  float u, v;
  unsigned int primID, geomID;
  unsigned int instID[EMB_MAX_INSTANCE_LEVEL_COUNT];
#if EMB_GEOMETRY_INSTANCE_ARRAY
  unsigned int instPrimID[EMB_MAX_INSTANCE_LEVEL_COUNT];
#endif
};

struct RTCRayHit { RTCRay ray; RTCHit hit; };

#define EMB_DECLARE_PACKET(N, AL)                                              \
  struct EMB_ALIGN(AL) RTCRay##N {                                             \
    float org_x[N], org_y[N], org_z[N], tnear[N];                              \
    float dir_x[N], dir_y[N], dir_z[N], time[N];                               \
    float tfar[N];                                                             \
    unsigned int mask[N], id[N], flags[N];                                     \
  };                                                                           \
  struct EMB_ALIGN(AL) RTCHit##N {                                             \
    float Ng_x[N], Ng_y[N], Ng_z[N];                                           \
    float u[N], v[N];                                                          \
    unsigned int primID[N], geomID[N];                                         \
    unsigned int instID[EMB_MAX_INSTANCE_LEVEL_COUNT][N];                      \
    EMB_HIT_INSTPRIM(N)                                                        \
  };                                                                           \
  struct RTCRayHit##N { RTCRay##N ray; RTCHit##N hit; };
#if EMB_GEOMETRY_INSTANCE_ARRAY
#define EMB_HIT_INSTPRIM(N) unsigned int instPrimID[EMB_MAX_INSTANCE_LEVEL_COUNT][N];
#else
#define EMB_HIT_INSTPRIM(N)
#endif
EMB_DECLARE_PACKET(4, 16)
EMB_DECLARE_PACKET(8, 32)
EMB_DECLARE_PACKET(16, 64)
#undef EMB_DECLARE_PACKET

// Opaque SOA packet types of run-time width N
struct RTCRayN;
struct RTCHitN;
struct RTCRayHitN;

// ---------------- callback argument structs ----------------
struct RTCFilterFunctionNArguments {
  int* valid;
  void* geometryUserPtr;
  RTCRayQueryContext* context;
  RTCRayN* ray;
  RTCHitN* hit;
  unsigned int N;
};
typedef void (*RTCFilterFunctionN)(const RTCFilterFunctionNArguments* args);

struct RTCIntersectFunctionNArguments {
  int* valid;
  void* geometryUserPtr;
  unsigned int primID;
  RTCRayQueryContext* context;
  RTCRayHitN* rayhit;
  unsigned int N;
  unsigned int geomID;
};
typedef void (*RTCIntersectFunctionN)(const RTCIntersectFunctionNArguments* args);

struct RTCOccludedFunctionNArguments {
  int* valid;
  void* geometryUserPtr;
  unsigned int primID;
  RTCRayQueryContext* context;
  RTCRayN* ray;
  unsigned int N;
  unsigned int geomID;
};
typedef void (*RTCOccludedFunctionN)(const RTCOccludedFunctionNArguments* args);

struct RTCBoundsFunctionArguments {
  void* geometryUserPtr;
  unsigned int primID;
  unsigned int timeStep;
  RTCBounds* bounds_o;
};
typedef void (*RTCBoundsFunction)(const RTCBoundsFunctionArguments* args);

// Intersect/occluded arguments. The real header has a trailing
// `float minWidthDistanceFactor` only if RTC_MIN_WIDTH (EMBREE_MIN_WIDTH, default OFF).
// We ALWAYS reserve it (zeroed): harmless if the library does not read it, and
// correct if it does. Never pass a shorter struct.
struct RTCIntersectArguments {
  RTCRayQueryFlags flags;
  RTCFeatureFlags feature_mask;
  RTCRayQueryContext* context;
  RTCFilterFunctionN filter;
  RTCIntersectFunctionN intersect;
  float minWidthDistanceFactor;  // reserve (see above)
};
struct RTCOccludedArguments {
  RTCRayQueryFlags flags;
  RTCFeatureFlags feature_mask;
  RTCRayQueryContext* context;
  RTCFilterFunctionN filter;
  RTCOccludedFunctionN occluded;
  float minWidthDistanceFactor;  // reserve (see above)
};
static inline void rtcInitIntersectArguments(RTCIntersectArguments* a) {
  a->flags = RTC_RAY_QUERY_FLAG_INCOHERENT;
  a->feature_mask = RTC_FEATURE_FLAG_ALL;
  a->context = nullptr; a->filter = nullptr; a->intersect = nullptr;
  a->minWidthDistanceFactor = 0.0f;
}
static inline void rtcInitOccludedArguments(RTCOccludedArguments* a) {
  a->flags = RTC_RAY_QUERY_FLAG_INCOHERENT;
  a->feature_mask = RTC_FEATURE_FLAG_ALL;
  a->context = nullptr; a->filter = nullptr; a->occluded = nullptr;
  a->minWidthDistanceFactor = 0.0f;
}

typedef void (*RTCErrorFunction)(void* userPtr, RTCError code, const char* str);
typedef bool (*RTCMemoryMonitorFunction)(void* ptr, ssize_t bytes, bool post);
typedef bool (*RTCProgressMonitorFunction)(void* ptr, double n);

}  // extern "C"

// ---------------- SOA accessors (offsets from rtcore_ray.h) ----------------
static inline float& RTCRayN_org_x(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[0 * N + i]; }
static inline float& RTCRayN_org_y(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[1 * N + i]; }
static inline float& RTCRayN_org_z(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[2 * N + i]; }
static inline float& RTCRayN_tnear(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[3 * N + i]; }
static inline float& RTCRayN_dir_x(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[4 * N + i]; }
static inline float& RTCRayN_dir_y(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[5 * N + i]; }
static inline float& RTCRayN_dir_z(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[6 * N + i]; }
static inline float& RTCRayN_time(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[7 * N + i]; }
static inline float& RTCRayN_tfar(RTCRayN* r, unsigned N, unsigned i) { return ((float*)r)[8 * N + i]; }
static inline unsigned& RTCRayN_mask(RTCRayN* r, unsigned N, unsigned i) { return ((unsigned*)r)[9 * N + i]; }
static inline unsigned& RTCRayN_id(RTCRayN* r, unsigned N, unsigned i) { return ((unsigned*)r)[10 * N + i]; }
static inline unsigned& RTCRayN_flags(RTCRayN* r, unsigned N, unsigned i) { return ((unsigned*)r)[11 * N + i]; }

static inline float& RTCHitN_Ng_x(RTCHitN* h, unsigned N, unsigned i) { return ((float*)h)[0 * N + i]; }
static inline float& RTCHitN_Ng_y(RTCHitN* h, unsigned N, unsigned i) { return ((float*)h)[1 * N + i]; }
static inline float& RTCHitN_Ng_z(RTCHitN* h, unsigned N, unsigned i) { return ((float*)h)[2 * N + i]; }
static inline float& RTCHitN_u(RTCHitN* h, unsigned N, unsigned i) { return ((float*)h)[3 * N + i]; }
static inline float& RTCHitN_v(RTCHitN* h, unsigned N, unsigned i) { return ((float*)h)[4 * N + i]; }
static inline unsigned& RTCHitN_primID(RTCHitN* h, unsigned N, unsigned i) { return ((unsigned*)h)[5 * N + i]; }
static inline unsigned& RTCHitN_geomID(RTCHitN* h, unsigned N, unsigned i) { return ((unsigned*)h)[6 * N + i]; }
static inline unsigned& RTCHitN_instID(RTCHitN* h, unsigned N, unsigned i, unsigned l) { return ((unsigned*)h)[7 * N + N * l + i]; }
#if EMB_GEOMETRY_INSTANCE_ARRAY
static inline unsigned& RTCHitN_instPrimID(RTCHitN* h, unsigned N, unsigned i, unsigned l) {
  return ((unsigned*)h)[7 * N + N * EMB_MAX_INSTANCE_LEVEL_COUNT + N * l + i];
}
#endif
static inline RTCRayN* RTCRayHitN_RayN(RTCRayHitN* rh, unsigned N) { return (RTCRayN*)&((float*)rh)[0 * N]; }
static inline RTCHitN* RTCRayHitN_HitN(RTCRayHitN* rh, unsigned N) { return (RTCHitN*)&((float*)rh)[12 * N]; }

// ---------------- compile-time layout checks (must hold for the config above) ----------------
#if EMB_MAX_INSTANCE_LEVEL_COUNT == 1 && EMB_GEOMETRY_INSTANCE_ARRAY
static_assert(sizeof(RTCRayQueryContext) == 8, "ctx");
static_assert(sizeof(RTCHit) == 48 && offsetof(RTCHit, instID) == 28 && offsetof(RTCHit, instPrimID) == 32, "hit");
static_assert(sizeof(RTCHit16) == 576, "hit16");
#endif
static_assert(sizeof(RTCRay) == 48 && offsetof(RTCRay, tfar) == 32 && offsetof(RTCRay, id) == 40, "ray");
static_assert(sizeof(RTCRayHit) == 96 && offsetof(RTCRayHit, hit) == 48, "rayhit");
static_assert(sizeof(RTCRay16) == 768 && alignof(RTCRay16) == 64, "ray16");
static_assert(offsetof(RTCRayHit16, hit) == 768 && offsetof(RTCRayHit8, hit) == 384 && offsetof(RTCRayHit4, hit) == 192, "rayhitN: hit at 12*N floats");
static_assert(sizeof(RTCBounds) == 32, "bounds");
static_assert(sizeof(RTCFilterFunctionNArguments) == 48 && offsetof(RTCFilterFunctionNArguments, N) == 40, "filter args");
static_assert(offsetof(RTCIntersectFunctionNArguments, context) == 24 && offsetof(RTCIntersectFunctionNArguments, N) == 40 &&
              offsetof(RTCIntersectFunctionNArguments, geomID) == 44, "isect args");
static_assert(offsetof(RTCOccludedFunctionNArguments, geomID) == 44, "occl args");
static_assert(sizeof(RTCBoundsFunctionArguments) == 24 && offsetof(RTCBoundsFunctionArguments, bounds_o) == 16, "bounds args");
static_assert(offsetof(RTCIntersectArguments, context) == 8 && offsetof(RTCIntersectArguments, intersect) == 24, "iargs");
static_assert(sizeof(RTCFeatureFlags) == 4 && sizeof(RTCRayQueryFlags) == 4 && sizeof(RTCFormat) == 4, "enum size");
