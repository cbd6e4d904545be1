// emb_loader.cpp -- dlopen/dlsym loader, device/error wrapper, run-time ABI verification.
#include "emb_api.h"
#include <dlfcn.h>
#include <cmath>
#include <cstring>
#include <cstdio>
#include <vector>

bool emb_load(EmbreeApi* api, const char* path, std::string* err) {
  *api = EmbreeApi{};
  // RTLD_LOCAL: keep Embree's (and its bundled TBB's) symbols out of the global namespace.
  void* h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
  if (!h) { if (err) *err = std::string("dlopen failed: ") + dlerror(); return false; }
  api->handle = h;
  std::string missing;
#define EMB_X(R, name, args)                                    \
  api->name = reinterpret_cast<R(*) args>(dlsym(h, #name));     \
  if (!api->name) missing += std::string(" ") + #name;
  EMB_REQUIRED_FUNCS(EMB_X)
#undef EMB_X
#define EMB_X(R, name, args) api->name = reinterpret_cast<R(*) args>(dlsym(h, #name));
  EMB_OPTIONAL_FUNCS(EMB_X)
#undef EMB_X
  if (!missing.empty()) {
    if (err) *err = "missing symbols:" + missing;
    dlclose(h); *api = EmbreeApi{};
    return false;
  }
  return true;
}

void emb_unload(EmbreeApi* api) {
  // NOTE: dlclose of libembree4 + TBB while TBB worker threads exist is risky; we
  // keep the library mapped for the life of the process (recommended).
  api->handle = nullptr;
}

static void emb_error_cb(void* user, RTCError code, const char* str) {
  EmbDevice* d = static_cast<EmbDevice*>(user);
  std::lock_guard<std::mutex> lk(d->mu);
  const char* name = (d->api && d->api->rtcGetErrorString) ? d->api->rtcGetErrorString(code) : nullptr;
  char buf[64];
  if (!name) { snprintf(buf, sizeof buf, "RTC_ERROR(%d)", (int)code); name = buf; }
  if (!d->errors.empty()) d->errors += "; ";
  d->errors += name;
  d->errors += ": ";
  d->errors += str ? str : "";
  d->n_errors++;
}

std::string EmbDevice::take_errors() {
  std::lock_guard<std::mutex> lk(mu);
  std::string s;
  s.swap(errors);
  return s;
}

bool emb_device_create(EmbDevice* d, const EmbreeApi* api, const char* config, std::string* err) {
  d->api = api;
  d->dev = api->rtcNewDevice(config);
  if (!d->dev) {
    RTCError e = api->rtcGetDeviceError(nullptr);
    const char* m = api->rtcGetDeviceLastErrorMessage ? api->rtcGetDeviceLastErrorMessage(nullptr) : "";
    if (err) *err = "rtcNewDevice failed: code " + std::to_string((int)e) + " " + (m ? m : "");
    return false;
  }
  api->rtcSetDeviceErrorFunction(d->dev, emb_error_cb, d);
  return true;
}

void emb_device_release(EmbDevice* d) {
  if (d->dev) d->api->rtcReleaseDevice(d->dev);
  d->dev = nullptr;
}

// ---------------- ABI verification ----------------
namespace {
struct VerifyState {
  unsigned ctx_words[8];
  int filter_calls = 0;
};
constexpr unsigned SENT = 0xCDCDCDCDu;
struct BigCtx {            // RTCRayQueryContext followed by sentinels, to see how much Embree uses
  RTCRayQueryContext ctx;
  unsigned pad[16];
  VerifyState* st;
};
void verify_filter(const RTCFilterFunctionNArguments* a) {
  BigCtx* c = reinterpret_cast<BigCtx*>(a->context);
  const unsigned* w = reinterpret_cast<const unsigned*>(a->context);
  for (int k = 0; k < 8; ++k) c->st->ctx_words[k] = w[k];
  c->st->filter_calls++;
}
}  // namespace

bool emb_verify_abi(EmbDevice* d, std::string* rep) {
  const EmbreeApi& A = *d->api;
  char line[512];
  bool ok = true;
  auto say = [&](const char* s) { *rep += s; *rep += "\n"; };
  ssize_t ver = A.rtcGetDeviceProperty(d->dev, RTC_DEVICE_PROPERTY_VERSION);
  snprintf(line, sizeof line, "version=%zd", ver); say(line);
  if (ver < 40400 || ver >= 50000) { say("FAIL: need Embree >= 4.4 < 5"); return false; }

  // object scene: one triangle (geomID 3) around the origin, z = 0
  RTCScene obj = A.rtcNewScene(d->dev);
  RTCGeometry tri = A.rtcNewGeometry(d->dev, RTC_GEOMETRY_TYPE_TRIANGLE);
  float* v = (float*)A.rtcSetNewGeometryBuffer(tri, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 12, 3);
  unsigned* ix = (unsigned*)A.rtcSetNewGeometryBuffer(tri, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, 1);
  const float V[9] = {-1, -1, 0, 2, -1, 0, -1, 2, 0};
  memcpy(v, V, sizeof V); ix[0] = 0; ix[1] = 1; ix[2] = 2;
  A.rtcSetGeometryIntersectFilterFunction(tri, verify_filter);
  A.rtcCommitGeometry(tri);
  A.rtcAttachGeometryByID(obj, tri, 3);
  A.rtcReleaseGeometry(tri);
  A.rtcCommitScene(obj);

  // top: instance array geomID 5, 3 instances translated by x = 0, 10, 20
  RTCScene top = A.rtcNewScene(d->dev);
  RTCGeometry ia = A.rtcNewGeometry(d->dev, RTC_GEOMETRY_TYPE_INSTANCE_ARRAY);
  A.rtcSetGeometryInstancedScene(ia, obj);
  float* xf = (float*)A.rtcSetNewGeometryBuffer(ia, RTC_BUFFER_TYPE_TRANSFORM, 0, RTC_FORMAT_FLOAT3X4_COLUMN_MAJOR, 48, 3);
  for (int i = 0; i < 3; ++i) {
    float M[12] = {1, 0, 0, 0, 1, 0, 0, 0, 1, 10.0f * i, 0, 0};
    memcpy(xf + 12 * i, M, sizeof M);
  }
  A.rtcCommitGeometry(ia);
  A.rtcAttachGeometryByID(top, ia, 5);
  A.rtcReleaseGeometry(ia);
  A.rtcCommitScene(top);

  // --- single ray, guarded buffer
  alignas(64) unsigned char buf[256];
  memset(buf, 0xCD, sizeof buf);
  RTCRayHit* rh = reinterpret_cast<RTCRayHit*>(buf);
  rh->ray = RTCRay{20.f, 0.f, 5.f, 0.f, 0.f, 0.f, -1.f, 0.f, 100.f, 0xFFFFFFFFu, 7u, 0u};
  rh->hit.geomID = RTC_INVALID_GEOMETRY_ID;
  VerifyState st{};
  BigCtx bc;
  memset(&bc, 0xCD, sizeof bc);
  rtcInitRayQueryContext(&bc.ctx);
  bc.st = &st;
  RTCIntersectArguments ia_args;
  rtcInitIntersectArguments(&ia_args);
  ia_args.context = &bc.ctx;
  A.rtcIntersect1(top, rh, &ia_args);
  const unsigned* hw = reinterpret_cast<const unsigned*>(&rh->hit);
  snprintf(line, sizeof line, "rtcIntersect1: tfar=%.9g geomID=%u primID=%u hit words[7..11]= %08x %08x %08x %08x %08x",
           rh->ray.tfar, rh->hit.geomID, rh->hit.primID, hw[7], hw[8], hw[9], hw[10], hw[11]);
  say(line);
  bool guard_ok = true;
  for (size_t k = sizeof(RTCRayHit); k < sizeof buf; ++k) if (buf[k] != 0xCD) guard_ok = false;
  // Level count L=1 with instance arrays => instID[0] at hit word 7 (=5), instPrimID[0] at word 8 (=2).
  // L=2 would give word 8 = 0xFFFFFFFF (instID[1]) and word 9 = 2.
  bool l1_ia = (rh->hit.geomID == 3 && hw[7] == 5 && hw[8] == 2);
  snprintf(line, sizeof line, "  -> MAX_INSTANCE_LEVEL_COUNT==1 && INSTANCE_ARRAY layout: %s; bytes past sizeof(RTCRayHit) untouched: %s",
           l1_ia ? "CONFIRMED" : "MISMATCH", guard_ok ? "yes" : "NO");
  say(line);
  ok = ok && l1_ia && guard_ok;
  snprintf(line, sizeof line, "filter saw context words: %08x %08x %08x %08x (calls=%d)  [expect 00000005 00000002 cdcdcdcd cdcdcdcd]",
           st.ctx_words[0], st.ctx_words[1], st.ctx_words[2], st.ctx_words[3], st.filter_calls);
  say(line);
  bool ctx_ok = st.filter_calls >= 1 && st.ctx_words[0] == 5 && st.ctx_words[1] == 2 && st.ctx_words[2] == SENT;
  ok = ok && ctx_ok;
  // After the query, Embree must have popped the stack back to INVALID.
  snprintf(line, sizeof line, "context after query: instID[0]=%08x instPrimID[0]=%08x next=%08x",
           bc.ctx.instID[0], bc.ctx.instPrimID[0], bc.pad[0]);
  say(line);

  // --- packet of 16, lane 3 active, guarded
  alignas(64) unsigned char pbuf[sizeof(RTCRayHit16) + 256];
  memset(pbuf, 0xCD, sizeof pbuf);
  RTCRayHit16* p = reinterpret_cast<RTCRayHit16*>(pbuf);
  alignas(64) int valid[16];
  for (int i = 0; i < 16; ++i) {
    valid[i] = (i == 3) ? -1 : 0;
    p->ray.org_x[i] = 10.f; p->ray.org_y[i] = 0.f; p->ray.org_z[i] = 5.f; p->ray.tnear[i] = 0.f;
    p->ray.dir_x[i] = 0.f; p->ray.dir_y[i] = 0.f; p->ray.dir_z[i] = -1.f; p->ray.time[i] = 0.f;
    p->ray.tfar[i] = 100.f; p->ray.mask[i] = ~0u; p->ray.id[i] = i; p->ray.flags[i] = 0;
    p->hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
  }
  st = VerifyState{};
  rtcInitRayQueryContext(&bc.ctx);
  A.rtcIntersect16(valid, top, p, &ia_args);
  const unsigned* ph = reinterpret_cast<const unsigned*>(&p->hit);
  bool p_ok = ph[6 * 16 + 3] == 3 && ph[7 * 16 + 3] == 5 && ph[8 * 16 + 3] == 1 &&
              std::fabs(p->ray.tfar[3] - 5.f) <= 1e-5f;  // 5 to rounding: Embree's AVX2 and AVX-512 kernels differ
  bool pguard = true;
  for (size_t k = sizeof(RTCRayHit16); k < sizeof pbuf; ++k) if (pbuf[k] != 0xCD) pguard = false;
  snprintf(line, sizeof line, "rtcIntersect16 lane3: tfar=%.9g geomID=%u instID=%u instPrimID=%u (SOA words 6/7/8 *16+3) -> %s; guard %s; lane0 tfar=%g (inactive lane untouched: %s)",
           p->ray.tfar[3], ph[6 * 16 + 3], ph[7 * 16 + 3], ph[8 * 16 + 3], p_ok ? "CONFIRMED" : "MISMATCH",
           pguard ? "ok" : "OVERWRITTEN", p->ray.tfar[0], p->ray.tfar[0] == 100.f ? "yes" : "no");
  say(line);
  ok = ok && p_ok && pguard;

  A.rtcReleaseScene(top);
  A.rtcReleaseScene(obj);
  std::string e = d->take_errors();
  if (!e.empty()) { say(("errors: " + e).c_str()); ok = false; }
  say(ok ? "ABI VERIFIED" : "ABI VERIFICATION FAILED");
  return ok;
}
