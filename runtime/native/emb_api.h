// emb_api.h -- run-time loaded Embree 4 function table (dlopen/dlsym).
#pragma once
#include "embree4_min.h"
#include <string>
#include <mutex>

// X(return type, name, (parameter list))  -- signatures from rtcore_*.h of Embree 4.4
#define EMB_REQUIRED_FUNCS(X)                                                                                     \
  X(RTCDevice, rtcNewDevice, (const char* config))                                                                \
  X(void, rtcRetainDevice, (RTCDevice))                                                                           \
  X(void, rtcReleaseDevice, (RTCDevice))                                                                          \
  X(ssize_t, rtcGetDeviceProperty, (RTCDevice, RTCDeviceProperty))                                                \
  X(RTCError, rtcGetDeviceError, (RTCDevice))                                                                     \
  X(void, rtcSetDeviceErrorFunction, (RTCDevice, RTCErrorFunction, void*))                                        \
  X(void, rtcSetDeviceMemoryMonitorFunction, (RTCDevice, RTCMemoryMonitorFunction, void*))                        \
  X(RTCScene, rtcNewScene, (RTCDevice))                                                                           \
  X(void, rtcRetainScene, (RTCScene))                                                                             \
  X(void, rtcReleaseScene, (RTCScene))                                                                            \
  X(unsigned int, rtcAttachGeometry, (RTCScene, RTCGeometry))                                                     \
  X(void, rtcAttachGeometryByID, (RTCScene, RTCGeometry, unsigned int))                                           \
  X(void, rtcDetachGeometry, (RTCScene, unsigned int))                                                            \
  X(RTCGeometry, rtcGetGeometry, (RTCScene, unsigned int))                                                        \
  X(void*, rtcGetGeometryUserDataFromScene, (RTCScene, unsigned int))                                             \
  X(void, rtcCommitScene, (RTCScene))                                                                             \
  X(void, rtcJoinCommitScene, (RTCScene))                                                                         \
  X(void, rtcSetSceneBuildQuality, (RTCScene, RTCBuildQuality))                                                   \
  X(void, rtcSetSceneFlags, (RTCScene, RTCSceneFlags))                                                            \
  X(RTCSceneFlags, rtcGetSceneFlags, (RTCScene))                                                                  \
  X(void, rtcGetSceneBounds, (RTCScene, RTCBounds*))                                                              \
  X(void, rtcSetSceneProgressMonitorFunction, (RTCScene, RTCProgressMonitorFunction, void*))                      \
  X(RTCGeometry, rtcNewGeometry, (RTCDevice, RTCGeometryType))                                                    \
  X(void, rtcRetainGeometry, (RTCGeometry))                                                                       \
  X(void, rtcReleaseGeometry, (RTCGeometry))                                                                      \
  X(void, rtcCommitGeometry, (RTCGeometry))                                                                       \
  X(void, rtcEnableGeometry, (RTCGeometry))                                                                       \
  X(void, rtcDisableGeometry, (RTCGeometry))                                                                      \
  X(void, rtcSetGeometryMask, (RTCGeometry, unsigned int))                                                        \
  X(void, rtcSetGeometryBuildQuality, (RTCGeometry, RTCBuildQuality))                                             \
  X(void, rtcSetSharedGeometryBuffer,                                                                             \
    (RTCGeometry, RTCBufferType, unsigned int slot, RTCFormat, const void* ptr, size_t byteOffset,                \
     size_t byteStride, size_t itemCount))                                                                        \
  X(void*, rtcSetNewGeometryBuffer,                                                                               \
    (RTCGeometry, RTCBufferType, unsigned int slot, RTCFormat, size_t byteStride, size_t itemCount))              \
  X(void*, rtcGetGeometryBufferData, (RTCGeometry, RTCBufferType, unsigned int slot))                             \
  X(void, rtcUpdateGeometryBuffer, (RTCGeometry, RTCBufferType, unsigned int slot))                               \
  X(void, rtcSetGeometryIntersectFilterFunction, (RTCGeometry, RTCFilterFunctionN))                               \
  X(void, rtcSetGeometryOccludedFilterFunction, (RTCGeometry, RTCFilterFunctionN))                                \
  X(void, rtcSetGeometryEnableFilterFunctionFromArguments, (RTCGeometry, bool))                                   \
  X(void, rtcSetGeometryUserData, (RTCGeometry, void*))                                                           \
  X(void*, rtcGetGeometryUserData, (RTCGeometry))                                                                 \
  X(void, rtcSetGeometryUserPrimitiveCount, (RTCGeometry, unsigned int))                                          \
  X(void, rtcSetGeometryBoundsFunction, (RTCGeometry, RTCBoundsFunction, void*))                                  \
  X(void, rtcSetGeometryIntersectFunction, (RTCGeometry, RTCIntersectFunctionN))                                  \
  X(void, rtcSetGeometryOccludedFunction, (RTCGeometry, RTCOccludedFunctionN))                                    \
  X(void, rtcInvokeIntersectFilterFromGeometry,                                                                   \
    (const RTCIntersectFunctionNArguments*, const RTCFilterFunctionNArguments*))                                  \
  X(void, rtcInvokeOccludedFilterFromGeometry,                                                                    \
    (const RTCOccludedFunctionNArguments*, const RTCFilterFunctionNArguments*))                                   \
  X(void, rtcSetGeometryInstancedScene, (RTCGeometry, RTCScene))                                                  \
  X(void, rtcSetGeometryInstancedScenes, (RTCGeometry, RTCScene*, size_t))                                        \
  X(void, rtcSetGeometryTransform, (RTCGeometry, unsigned int timeStep, RTCFormat, const void* xfm))              \
  X(void, rtcGetGeometryTransform, (RTCGeometry, float time, RTCFormat, void* xfm))                               \
  X(void, rtcGetGeometryTransformEx, (RTCGeometry, unsigned int instPrimID, float time, RTCFormat, void* xfm))    \
  X(void, rtcIntersect1, (RTCScene, RTCRayHit*, RTCIntersectArguments*))                                          \
  X(void, rtcIntersect4, (const int*, RTCScene, RTCRayHit4*, RTCIntersectArguments*))                             \
  X(void, rtcIntersect8, (const int*, RTCScene, RTCRayHit8*, RTCIntersectArguments*))                             \
  X(void, rtcIntersect16, (const int*, RTCScene, RTCRayHit16*, RTCIntersectArguments*))                           \
  X(void, rtcOccluded1, (RTCScene, RTCRay*, RTCOccludedArguments*))                                               \
  X(void, rtcOccluded4, (const int*, RTCScene, RTCRay4*, RTCOccludedArguments*))                                  \
  X(void, rtcOccluded8, (const int*, RTCScene, RTCRay8*, RTCOccludedArguments*))                                  \
  X(void, rtcOccluded16, (const int*, RTCScene, RTCRay16*, RTCOccludedArguments*))                                \
  X(void, rtcForwardIntersect1, (const RTCIntersectFunctionNArguments*, RTCScene, RTCRay*, unsigned int instID))  \
  X(void, rtcForwardIntersect1Ex,                                                                                 \
    (const RTCIntersectFunctionNArguments*, RTCScene, RTCRay*, unsigned int instID, unsigned int instPrimID))     \
  X(void, rtcForwardOccluded1, (const RTCOccludedFunctionNArguments*, RTCScene, RTCRay*, unsigned int instID))    \
  X(void, rtcForwardOccluded1Ex,                                                                                  \
    (const RTCOccludedFunctionNArguments*, RTCScene, RTCRay*, unsigned int instID, unsigned int instPrimID))

// present since 4.3 / 4.4; loaded if available (nullptr otherwise)
#define EMB_OPTIONAL_FUNCS(X)                                  \
  X(const char*, rtcGetErrorString, (RTCError))                \
  X(const char*, rtcGetDeviceLastErrorMessage, (RTCDevice))

struct EmbreeApi {
  void* handle = nullptr;
#define EMB_X(R, name, args) R(*name) args = nullptr;
  EMB_REQUIRED_FUNCS(EMB_X)
  EMB_OPTIONAL_FUNCS(EMB_X)
#undef EMB_X
};

// Loads the library at `path` (RTLD_NOW|RTLD_LOCAL) and resolves all symbols.
// Returns false and fills *err on failure.
bool emb_load(EmbreeApi* api, const char* path, std::string* err);
void emb_unload(EmbreeApi* api);

// Device wrapper: error callback accumulates messages (thread-safe).
struct EmbDevice {
  const EmbreeApi* api = nullptr;
  RTCDevice dev = nullptr;
  std::mutex mu;
  std::string errors;   // all errors since last take_errors()
  int n_errors = 0;
  std::string take_errors();
};
// Creates the device with `config`, installs the error callback.
bool emb_device_create(EmbDevice* d, const EmbreeApi* api, const char* config, std::string* err);
void emb_device_release(EmbDevice* d);

// Empirically verifies the ABI assumptions of embree4_min.h against the loaded
// library (version, instance-level count, instance-array fields in RTCHit and
// RTCRayQueryContext, RTCHit16 SOA offsets). Returns false + message on mismatch.
bool emb_verify_abi(EmbDevice* d, std::string* report);
