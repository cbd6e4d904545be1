// tracer.cpp -- instlod's compiled two-level tracer over Embree 4 (the libembree4 the embreex wheel ships).
//
// Loaded from Python with ctypes (runtime/native.py); a plain C ABI (inl_* functions), no Python API.
// Embree is not linked at build time: emb_loader.cpp dlopen()s the library whose path Python hands in.
//
// The arrangement (docs/runtime.md, "The compiled tracer"):
//
//   top scene (scene-relative float32 frame, world axes)
//     ├─ one INSTANCE_ARRAY per instance group: every instance's transform (object -> scene frame),
//     │    all pointing at the group's pack PROXY scene
//     └─ the terrain: a triangle mesh (optional)
//   proxy scene of a pack: one USER geometry, one primitive whose bounds hold every level of the pack
//     and every imposter card it can show (fixed: the top level never changes when levels change)
//   level scene of (pack, level): one triangle mesh in object space (built when a level is first used)
//
// The proxy's intersect callback reads the instance's current level (an array written by
// inl_group_set_levels) and traces the ray, already in object space, in that level's scene (a nested
// query), or intersects the imposter card that faces the ray.  A level change is one int16 written:
// nothing is rebuilt.  Alpha (MASK / BLEND materials and imposter texels) is decided inside the traversal
// by the one alpha rule of runtime/materials.py, bit for bit (hash_uniform below is hashes.py's).
//
// Thread safety: inl_trace / inl_occluded may run concurrently on one scene (from several Python threads
// or the threads they start); anything that changes a scene (levels, builds, releases) must not overlap a
// trace of that scene (runtime/native.py holds a readers-writer lock).
#include "emb_api.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <cstdlib>
#include <limits>
#include <memory>
#include <new>
#include <mutex>
#include <string>
#include <thread>
#include <type_traits>
#include <vector>
#include <xmmintrin.h>

#define INL_EXPORT extern "C" __attribute__((visibility("default")))

namespace {

thread_local std::string t_error;  // the last error of this thread (inl_last_error)

int fail(const std::string& msg) {
  t_error = msg;
  return -1;
}

// ------------------------------------------------------------------------------------------------
// The one alpha rule's hash (runtime/hashes.py: hash_uniform), bit for bit
// ------------------------------------------------------------------------------------------------

inline uint64_t mix_key(uint64_t h, uint64_t k) {
  h = (h ^ k) * 0xBF58476D1CE4E5B9ull;
  return h ^ (h >> 31);
}

inline double hash_uniform3(uint64_t a, uint64_t b, uint64_t c) {
  uint64_t h = 0x9E3779B97F4A7C15ull;
  h = mix_key(h, a);
  h = mix_key(h, b);
  h = mix_key(h, c);
  h ^= h >> 30;
  h *= 0xBF58476D1CE4E5B9ull;
  h ^= h >> 27;
  h *= 0x94D049BB133111EBull;
  h ^= h >> 31;
  return static_cast<double>(h >> 11) * (1.0 / 9007199254740992.0);
}

inline double hash_uniform4(uint64_t a, uint64_t b, uint64_t c, uint64_t d) {
  uint64_t h = 0x9E3779B97F4A7C15ull;
  h = mix_key(h, a);
  h = mix_key(h, b);
  h = mix_key(h, c);
  h = mix_key(h, d);
  h ^= h >> 30;
  h *= 0xBF58476D1CE4E5B9ull;
  h ^= h >> 27;
  h *= 0x94D049BB133111EBull;
  h ^= h >> 31;
  return static_cast<double>(h >> 11) * (1.0 / 9007199254740992.0);
}

constexpr uint64_t CARD_KEY = 0x5EED;  // runtime/materials.py: CARD_KEY
constexpr uint64_t SLAB_KEY = 0x51AB;  // which of two knots' slab sets a ray between them takes
constexpr int MODE_OPAQUE = 0, MODE_MASK = 1, MODE_BLEND = 2;

// ------------------------------------------------------------------------------------------------
// Data
// ------------------------------------------------------------------------------------------------

struct Device {
  EmbreeApi api;
  EmbDevice dev;
  // Rays a packet (4, 8 or 16): the widest Embree traces natively on this CPU (16 on AVX-512, 8 on
  // AVX2; a width it does not support natively it emulates, several times slower), or INSTLOD_PACKET.
  unsigned packet = 16;
};

// Embree's packet types and calls by width.
template <unsigned PW> struct Packet;
template <> struct Packet<4> {
  using RayHit = RTCRayHit4;
  using Ray = RTCRay4;
  static void intersect(const EmbreeApi& A, const int* v, RTCScene s, RayHit* r, RTCIntersectArguments* a) { A.rtcIntersect4(v, s, r, a); }
  static void occluded(const EmbreeApi& A, const int* v, RTCScene s, Ray* r, RTCOccludedArguments* a) { A.rtcOccluded4(v, s, r, a); }
};
template <> struct Packet<8> {
  using RayHit = RTCRayHit8;
  using Ray = RTCRay8;
  static void intersect(const EmbreeApi& A, const int* v, RTCScene s, RayHit* r, RTCIntersectArguments* a) { A.rtcIntersect8(v, s, r, a); }
  static void occluded(const EmbreeApi& A, const int* v, RTCScene s, Ray* r, RTCOccludedArguments* a) { A.rtcOccluded8(v, s, r, a); }
};
template <> struct Packet<16> {
  using RayHit = RTCRayHit16;
  using Ray = RTCRay16;
  static void intersect(const EmbreeApi& A, const int* v, RTCScene s, RayHit* r, RTCIntersectArguments* a) { A.rtcIntersect16(v, s, r, a); }
  static void occluded(const EmbreeApi& A, const int* v, RTCScene s, Ray* r, RTCOccludedArguments* a) { A.rtcOccluded16(v, s, r, a); }
};

// ``f(std::integral_constant<unsigned, W>)`` for packet width ``width`` (4, 8, anything else 16).
template <class F>
inline void with_width(unsigned width, F f) {
  if (width == 4) f(std::integral_constant<unsigned, 4>{});
  else if (width == 8) f(std::integral_constant<unsigned, 8>{});
  else f(std::integral_constant<unsigned, 16>{});
}

struct Texture {
  int w = 0, h = 0;
  std::vector<uint8_t> alpha;  // h * w, row 0 = the image's top (v = 1)
};

struct Material {
  int mode = MODE_OPAQUE;
  float cutoff = 0.5f;
  float factor_a = 1.0f;
  int tex = -1;
  bool test = false;  // needs the alpha test (not OPAQUE, and a texture or factor alpha < 1)
};

struct Pack;

struct Level {
  Pack* pack = nullptr;
  int index = 0;
  RTCScene scene = nullptr;
  size_t triangles = 0, vertices = 0;
  bool alpha = false;             // some triangle's material needs the alpha test
  std::vector<uint32_t> indices;  // (m, 3), kept only when ``alpha``
  std::vector<float> uvs;         // (n, 2), kept only when ``alpha``
  std::vector<uint16_t> face_mat; // (m,), kept only when ``alpha``
};

struct Imposter {
  int tile = 0, n_views = 0;
  std::vector<float> views, right, up;  // (V, 3) each
  std::vector<float> vx, vy, vz;        // the views again, by component (V padded to 4: dot products 4 at a time)
  float center[3] = {0, 0, 0};
  float half = 1.0f, inv_half = 1.0f;
  std::vector<uint8_t> alpha;           // (V, T, T)
  std::vector<float> depth;             // (V, T, T) along f from the centre plane; +inf where empty
  std::vector<float> zmin, zmax;        // (V,) the finite depth range of each view (zmin > zmax: empty)
  // Slab sets (the bake's calibration, format 1.5): S sets of slabs, one per distinct scale of the
  // pack's slab table; a ray takes the set of the table's knot nearest its elevation (between two
  // knots, one or the other with the probability that interpolates them: SLAB_KEY).
  int n_sets = 1;
  std::vector<float> knot_sin;          // (K,) increasing sines of the knots' elevations
  std::vector<int> knot_set;            // (K,) the slab set of each knot
  std::vector<float> knot_alpha;        // (K,) what each knot multiplies partly covered texels' alpha by (format 1.6)
  bool alpha_scaled = false;            // some knot's alpha scale is not 1
  std::vector<float> thickness;         // (S,) the largest of ``thick`` per set (object units)
  std::vector<float> thick;             // (S, V, T, T) how far behind its depth each texel is solid
  std::vector<uint8_t> solid;           // (V, T, T) 255 where the texel and its 4 neighbours are opaque
  // (V, T, T) the plane of a solid texel's surface: depth at the texel centre and its slopes (object
  // units per texel along columns and rows); plane_ok 0 where the neighbours do not continue it (a
  // step in depth): that texel is a slab.
  std::vector<float> plane_z, plane_gi, plane_gj;
  std::vector<uint8_t> plane_ok;
  float texel = 0.0f;                   // a texel's width (object units)
  // (V, 4) per view the texel rectangle [i0, i1) x [j0, j1) holding every texel with alpha (rect_a)
  // and every opaque interior texel (rect_s); i0 >= i1 where there is none.  A ray is walked only
  // across it.
  std::vector<int> rect_a, rect_s;
  // (S, V, NB, NB) per slab set and block of BLOCK x BLOCK texels the depth range [bmin, bmax] within which a ray can
  // meet one of its texels with alpha (_a) or its opaque interior texels (_s); +inf, -inf where it
  // holds none.  The walk skips a block whose range the ray's depth across it misses.
  std::vector<float> bmin_a, bmax_a, bmin_s, bmax_s;
  int nb = 0;
  float plane_reach = 0.0f;             // how far a plane stands in front of / behind its texel's depth
  std::vector<int> opposite;            // (V,) the view facing view k from the other side (same elevation)
  float top_sin = 1.0f;                 // sin of the highest view elevation
  float far_side_sin = 1.0f;            // sin of halfway from it to straight down: rays steeper try the opposite view
  bool relief = false;                  // depth given: the parallax-corrected (relief) intersection
};

// float(b) / 255 for every byte (float32, as runtime/materials.py divides): a table, not a division.
struct ByteAlpha {
  float v[256];
  ByteAlpha() { for (int b = 0; b < 256; ++b) v[b] = static_cast<float>(b) / 255.0f; }
};
const ByteAlpha BYTE_ALPHA;

struct Scene;

struct Pack {
  Scene* scene = nullptr;
  int n_levels = 0;
  std::vector<Material> mats;
  std::vector<Texture> tex;
  std::vector<Level*> levels;
  bool has_imp = false;
  Imposter imp;
  float lo[3], hi[3];
  RTCScene proxy = nullptr;
};

struct Group {
  Pack* pack = nullptr;
  uint32_t n = 0;
  int64_t first = 0;
  std::vector<float> xfm;      // (n, 12) column-major 3x4 + 16 bytes of padding (Embree reads 16 at a time)
  std::vector<int16_t> level;  // (n,) current level: -1 none, 0..L-1 mesh, L imposter
  RTCGeometry ia = nullptr;
  RTCScene instanced = nullptr; // what the instance array instances: the pack's proxy, or one level's
                                // scene when every instance has that level (Embree's own instancing)
};

struct Scene {
  Device* dev = nullptr;
  RTCScene top = nullptr;
  std::vector<Pack*> packs;
  std::vector<Group*> groups;
  unsigned terrain_id = RTC_INVALID_GEOMETRY_ID;
  double origin[3] = {0, 0, 0};
  double lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0};  // scene-relative box of everything traceable (padded)
  double near_lo[3] = {0, 0, 0}, near_hi[3] = {0, 0, 0};  // that box grown by its largest side
  bool dirty = true;                              // the top scene needs a commit
};

// The context of a query: Embree's, then ours.  Per-ray arrays are indexed by the ray's ``id``.
struct QueryCtx {
  RTCRayQueryContext base;
  const Scene* scene;
  const uint64_t* seeds;
  int16_t* out_level;  // intersect only (nullptr for occlusion)
  int16_t* out_view;
  int64_t instance;    // nested queries: the global instance id (for the alpha hash)
};

std::string take(Device* d) { return d->dev.take_errors(); }

int check(Device* d, const char* what) {
  std::string e = take(d);
  if (!e.empty()) return fail(std::string("Embree (") + what + "): " + e);
  return 0;
}

// ------------------------------------------------------------------------------------------------
// Alpha inside the traversal
// ------------------------------------------------------------------------------------------------

// The texel alpha of material m at uv (nearest texel, REPEAT), as runtime/materials.py PackLook.texel
// computes it in float32.
inline float material_alpha(const Pack* p, const Material& m, float u, float v) {
  float a = m.factor_a;
  if (m.tex >= 0) {
    const Texture& t = p->tex[m.tex];
    float uu = u - std::floor(u);
    float vv = v - std::floor(v);
    long col = static_cast<long>(uu * static_cast<float>(t.w));
    long row = static_cast<long>((1.0f - vv) * static_cast<float>(t.h));
    if (col > t.w - 1) col = t.w - 1;
    if (row > t.h - 1) row = t.h - 1;
    if (col < 0) col = 0;
    if (row < 0) row = 0;
    a = a * BYTE_ALPHA.v[t.alpha[static_cast<size_t>(row) * t.w + col]];
  }
  return a;
}

// The intersect/occluded filter of a level's triangles: reject hits the alpha rule does not keep.
void level_filter(const RTCFilterFunctionNArguments* args) {
  const Level* L = static_cast<const Level*>(args->geometryUserPtr);
  const QueryCtx* ctx = reinterpret_cast<const QueryCtx*>(args->context);
  const Pack* p = L->pack;
  const unsigned N = args->N;
  for (unsigned i = 0; i < N; ++i) {
    if (args->valid[i] == 0) continue;
    unsigned tri = RTCHitN_primID(args->hit, N, i);
    const Material& m = p->mats[L->face_mat[tri]];
    if (!m.test) continue;
    float bu = RTCHitN_u(args->hit, N, i), bv = RTCHitN_v(args->hit, N, i);
    float w0 = 1.0f - bu - bv;
    const uint32_t* c = &L->indices[3 * static_cast<size_t>(tri)];
    float u = 0.0f, v = 0.0f;
    if (!L->uvs.empty()) {
      u = w0 * L->uvs[2 * c[0]] + bu * L->uvs[2 * c[1]] + bv * L->uvs[2 * c[2]];
      v = w0 * L->uvs[2 * c[0] + 1] + bu * L->uvs[2 * c[1] + 1] + bv * L->uvs[2 * c[2] + 1];
    }
    float a = L->uvs.empty() ? m.factor_a : material_alpha(p, m, u, v);
    bool keep;
    if (m.mode == MODE_MASK) {
      keep = a >= m.cutoff;
    } else {
      unsigned rid = RTCRayN_id(args->ray, N, i);
      // Nested (through a proxy): the instance is the query's; direct instancing: Embree's stack.
      int64_t inst = ctx->instance >= 0 ? ctx->instance
                                        : ctx->scene->groups[args->context->instID[0]]->first +
                                              static_cast<int64_t>(args->context->instPrimID[0]);
      keep = hash_uniform3(ctx->seeds[rid], static_cast<uint64_t>(inst), tri) < static_cast<double>(a);
    }
    if (!keep) args->valid[i] = 0;
  }
}

// ------------------------------------------------------------------------------------------------
// The imposter card that faces the ray
// ------------------------------------------------------------------------------------------------

struct CardHit {
  float t, nx, ny, nz, x, y;
  int view;
};

// The largest of the four lanes, in every lane.
inline __m128 lanes_max(__m128 m) {
  m = _mm_max_ps(m, _mm_shuffle_ps(m, m, _MM_SHUFFLE(2, 3, 0, 1)));
  return _mm_max_ps(m, _mm_shuffle_ps(m, m, _MM_SHUFFLE(1, 0, 3, 2)));
}

// The dot products of the unit direction w with every baked view, four views at a time (SSE), into
// ``dots`` (the padding lanes, copies of view 0, set to -inf: they never count); returns the groups of
// four and sets ``*best`` to the largest in every lane.
inline int view_dots(const Imposter& im, float wx, float wy, float wz, float* dots, __m128* best) {
  const int groups = static_cast<int>(im.vx.size()) / 4;
  const __m128 x = _mm_set1_ps(wx), y = _mm_set1_ps(wy), z = _mm_set1_ps(wz);
  __m128 m = _mm_set1_ps(-std::numeric_limits<float>::infinity());
  for (int gi = 0; gi < groups; ++gi) {
    const __m128 d = _mm_add_ps(_mm_add_ps(_mm_mul_ps(_mm_loadu_ps(&im.vx[4 * gi]), x),
                                           _mm_mul_ps(_mm_loadu_ps(&im.vy[4 * gi]), y)),
                                _mm_mul_ps(_mm_loadu_ps(&im.vz[4 * gi]), z));
    _mm_store_ps(&dots[4 * gi], d);
    m = _mm_max_ps(m, d);
  }
  for (int k = im.n_views; k < 4 * groups; ++k) dots[k] = -std::numeric_limits<float>::infinity();
  *best = lanes_max(m);
  return groups;
}

// The first view whose dot product equals ``m`` (the same value in every lane), or -1.
inline int first_equal(const float* dots, int groups, __m128 m) {
  for (int gi = 0; gi < groups; ++gi) {
    const int bits = _mm_movemask_ps(_mm_cmpeq_ps(_mm_load_ps(&dots[4 * gi]), m));
    if (bits) return 4 * gi + __builtin_ctz(static_cast<unsigned>(bits));
  }
  return -1;
}

// The baked view nearest the unit direction w: the first of the largest dot products (numpy's argmax, as
// runtime/imposter.py nearest_view), four views at a time without a branch per view.  (A padding lane
// equals view 0's dot product, so the largest is always a real view's.)
inline int nearest_view(const Imposter& im, float wx, float wy, float wz) {
  alignas(16) float dots[64];
  __m128 best;
  const int groups = view_dots(im, wx, wy, wz, dots, &best);
  const int k = first_equal(dots, groups, best);
  return k < 0 ? 0 : k;
}

// Object-space ray (o, d) against pack p's imposter card: the upright card through the imposter centre
// facing the ray (normal: the horizontal part of -d, or -d itself within 0.05 of vertical), textured by
// the baked view nearest to -d; alpha by the rule (seed, instance, CARD_KEY).  Same geometry as the
// embreex cards (runtime/arrangement.py: card_corners), faced per ray instead of per camera.
__attribute__((always_inline)) inline bool card_intersect(const Pack* p, float ox, float oy, float oz, float dx, float dy, float dz, float tnear,
                           float tfar, uint64_t seed, int64_t instance, CardHit* out) {
  const Imposter& im = p->imp;
  float dd = dx * dx + dy * dy + dz * dz;
  if (!(dd > 0.0f)) return false;
  float il = 1.0f / std::sqrt(dd);
  float wx = -dx * il, wy = -dy * il, wz = -dz * il;  // toward where the ray comes from
  float hh = wx * wx + wz * wz;
  float nx, ny, nz;
  if (hh < 0.0025f) {  // within 0.05 of vertical
    nx = wx; ny = wy; nz = wz;
  } else {
    float ih = 1.0f / std::sqrt(hh);
    nx = wx * ih; ny = 0.0f; nz = wz * ih;
  }
  float denom = dx * nx + dy * ny + dz * nz;
  if (!(denom < 0.0f)) return false;
  float t = ((im.center[0] - ox) * nx + (im.center[1] - oy) * ny + (im.center[2] - oz) * nz) / denom;
  if (!(t > tnear && t < tfar)) return false;
  const int best = nearest_view(im, wx, wy, wz);
  float qx = ox + t * dx - im.center[0], qy = oy + t * dy - im.center[1], qz = oz + t * dz - im.center[2];
  const float* r = &im.right[3 * best];
  const float* u = &im.up[3 * best];
  float x = (qx * r[0] + qy * r[1] + qz * r[2]) * im.inv_half;
  float y = (qx * u[0] + qy * u[1] + qz * u[2]) * im.inv_half;
  float T = static_cast<float>(im.tile);
  float fc = std::floor((x + 1.0f) * T / 2.0f), fr = std::floor((1.0f - y) * T / 2.0f);
  if (!(fc >= 0.0f && fc < T && fr >= 0.0f && fr < T)) return false;
  size_t col = static_cast<size_t>(fc), row = static_cast<size_t>(fr);
  float a = BYTE_ALPHA.v[im.alpha[(static_cast<size_t>(best) * im.tile + row) * im.tile + col]];
  if (!(hash_uniform3(seed, static_cast<uint64_t>(instance), CARD_KEY) < static_cast<double>(a))) return false;
  *out = CardHit{t, nx, ny, nz, x, y, best};
  return true;
}

// Levels with at least this many triangles get Embree's high-quality build (inl_level_build).
constexpr size_t HIGH_QUALITY_MIN_TRIANGLES = 16384;

constexpr int BLOCK_SHIFT = 3;  // blocks of 8 x 8 texels
constexpr int BLOCK = 1 << BLOCK_SHIFT;

// View k of the imposter as the surface it saw, seen from the ray's own direction (relief mapping):
// view k's texel (i, j) stands for the surface point centre + h (x r + y u) + depth f; a ray meets it
// where, inside that texel's column, its distance along f is within the texel's slab [depth, depth +
// thick] (thick: see inl_pack_imposter).  The ray is walked texel by texel (a 2-D DDA over the tile)
// through the depth range of the view, and the first texel it meets whose alpha the draw accepts is
// the hit: silhouettes and depths right from directions the view was not baked at.  ``interior``:
// only the view's opaque interior texels count.
inline bool relief_view(const Imposter& im, int k, float ox, float oy, float oz, float dx, float dy, float dz,
                        float tnear, float tfar, double draw, CardHit* out, bool interior, int set,
                        float alpha_mul) {
  if (!(im.zmin[k] <= im.zmax[k])) return false;  // an empty view
  const float* v = &im.views[3 * k];               // toward the view's camera: f = -v
  const float* r = &im.right[3 * k];
  const float* u = &im.up[3 * k];
  const float qx = ox - im.center[0], qy = oy - im.center[1], qz = oz - im.center[2];
  const float Z0 = -(qx * v[0] + qy * v[1] + qz * v[2]), dZ = -(dx * v[0] + dy * v[1] + dz * v[2]);
  if (!(dZ > 0.0f)) return false;
  const float T = static_cast<float>(im.tile), halfT = 0.5f * T;
  // Tile coordinates (continuous: texel (i, j) spans [i, i + 1) x [j, j + 1)) along the ray.
  const float c0 = ((qx * r[0] + qy * r[1] + qz * r[2]) * im.inv_half + 1.0f) * halfT;
  const float dc = (dx * r[0] + dy * r[1] + dz * r[2]) * im.inv_half * halfT;
  const float r0 = (1.0f - (qx * u[0] + qy * u[1] + qz * u[2]) * im.inv_half) * halfT;
  const float dr = -(dx * u[0] + dy * u[1] + dz * u[2]) * im.inv_half * halfT;
  float t0 = (im.zmin[k] - im.plane_reach - Z0) / dZ;
  float t1 = (im.zmax[k] + std::max(im.thickness[set], im.plane_reach + im.texel) - Z0) / dZ;
  if (t0 < tnear) t0 = tnear;
  if (t1 > tfar) t1 = tfar;
  // Clip to the view's rectangle of texels that can be met (within the tile) in both tile axes.
  const int* rect = &(interior ? im.rect_s : im.rect_a)[4 * static_cast<size_t>(k)];
  if (rect[0] >= rect[1] || rect[2] >= rect[3]) return false;
  const float lim[2][4] = {{c0, dc, static_cast<float>(rect[0]), static_cast<float>(rect[1])},
                           {r0, dr, static_cast<float>(rect[2]), static_cast<float>(rect[3])}};
  for (int a = 0; a < 2; ++a) {
    const float s0 = lim[a][0], ds = lim[a][1], lo = lim[a][2], hi = lim[a][3];
    if (ds == 0.0f) {
      if (!(s0 >= lo && s0 < hi)) return false;
      continue;
    }
    float ta = (lo - s0) / ds, tb = (hi - s0) / ds;
    if (ta > tb) std::swap(ta, tb);
    if (ta > t0) t0 = ta;
    if (tb < t1) t1 = tb;
  }
  if (!(t0 < t1)) return false;
  // DDA over the texels the ray crosses between t0 and t1.
  float cc = c0 + dc * t0, rr = r0 + dr * t0;
  int i = static_cast<int>(std::floor(cc)), j = static_cast<int>(std::floor(rr));
  const int T_i = im.tile;
  i = std::min(std::max(i, 0), T_i - 1);
  j = std::min(std::max(j, 0), T_i - 1);
  const int si = dc > 0.0f ? 1 : -1, sj = dr > 0.0f ? 1 : -1;
  const float inf = std::numeric_limits<float>::infinity();
  const float ddi = dc != 0.0f ? std::fabs(1.0f / dc) : inf, ddj = dr != 0.0f ? std::fabs(1.0f / dr) : inf;
  float ti = dc != 0.0f ? t0 + ((dc > 0.0f ? (i + 1) - cc : cc - i) * ddi) : inf;
  float tj = dr != 0.0f ? t0 + ((dr > 0.0f ? (j + 1) - rr : rr - j) * ddj) : inf;
  float t_in = t0;
  const size_t base = static_cast<size_t>(k) * T_i * T_i;
  const float* thick = im.thick.data() + static_cast<size_t>(set) * im.n_views * T_i * T_i;  // this set's
  const size_t bbase = (static_cast<size_t>(set) * im.n_views + k) * im.nb * im.nb;
  const float* bmin = interior ? im.bmin_s.data() : im.bmin_a.data();
  const float* bmax = interior ? im.bmax_s.data() : im.bmax_a.data();
  int cur_bi = -1, cur_bj = -1;
  for (int steps = 0; steps < 4 * T_i + 4; ++steps) {
    const int bi = i >> BLOCK_SHIFT, bj = j >> BLOCK_SHIFT;
    if (bi != cur_bi || bj != cur_bj) {  // a new block: skip it if nothing in it can be met
      cur_bi = bi;
      cur_bj = bj;
      const size_t b = bbase + static_cast<size_t>(bj) * im.nb + bi;
      const float tbi = dc > 0.0f ? ((bi + 1) * BLOCK - c0) / dc : dc < 0.0f ? (bi * BLOCK - c0) / dc : inf;
      const float tbj = dr > 0.0f ? ((bj + 1) * BLOCK - r0) / dr : dr < 0.0f ? (bj * BLOCK - r0) / dr : inf;
      const float tbe = std::min(std::min(tbi, tbj), t1);
      if (!(bmin[b] <= Z0 + dZ * tbe && bmax[b] >= Z0 + dZ * t_in)) {
        if (tbe >= t1) return false;
        t_in = tbe;
        if (tbi <= tbj) {
          i = dc > 0.0f ? (bi + 1) * BLOCK : bi * BLOCK - 1;
          j = std::min(std::max(static_cast<int>(std::floor(r0 + dr * tbe)), bj * BLOCK),
                       std::min(bj * BLOCK + BLOCK, T_i) - 1);
        } else {
          j = dr > 0.0f ? (bj + 1) * BLOCK : bj * BLOCK - 1;
          i = std::min(std::max(static_cast<int>(std::floor(c0 + dc * tbe)), bi * BLOCK),
                       std::min(bi * BLOCK + BLOCK, T_i) - 1);
        }
        if (i < 0 || i >= T_i || j < 0 || j >= T_i) return false;
        ti = dc != 0.0f ? ((dc > 0.0f ? i + 1 : i) - c0) / dc : inf;
        tj = dr != 0.0f ? ((dr > 0.0f ? j + 1 : j) - r0) / dr : inf;
        continue;
      }
    }
    const float t_out = std::min(std::min(ti, tj), t1);
    const size_t idx = base + static_cast<size_t>(j) * T_i + i;
    const uint8_t ab = interior ? im.solid[idx] : im.alpha[idx];
    if (ab && im.plane_ok[idx]) {
      // A solid texel whose neighbours continue its surface: the ray against the surface's plane
      // inside the texel's column (covered from the plane to its slab's depth behind it, at least a
      // texel: the solid's inside; no gaps between the planes of a curved surface).
      // A box around the plane (a slab) would stand out of the surface by up to half the texel's
      // depth range, and seen from another direction that is the silhouette grown by it.
      const float ci = c0 + dc * t_in - (static_cast<float>(i) + 0.5f);
      const float ri = r0 + dr * t_in - (static_cast<float>(j) + 0.5f);
      const float co = c0 + dc * t_out - (static_cast<float>(i) + 0.5f);
      const float ro = r0 + dr * t_out - (static_cast<float>(j) + 0.5f);
      const float pz = im.plane_z[idx], gi = im.plane_gi[idx], gj = im.plane_gj[idx];
      const float f_in = Z0 + dZ * t_in - (pz + gi * ci + gj * ri);
      const float f_out = Z0 + dZ * t_out - (pz + gi * co + gj * ro);
      if (f_out >= 0.0f && f_in <= std::max(im.texel, thick[idx])) {
        float th = t_in;
        if (f_in < 0.0f) th = t_in + (t_out - t_in) * (-f_in / (f_out - f_in));
        if (th > t_out) th = t_out;
        if (!(th >= tnear && th < tfar)) return false;
        const float x = (c0 + dc * th) / halfT - 1.0f, y = 1.0f - (r0 + dr * th) / halfT;
        *out = CardHit{th, v[0], v[1], v[2], x, y, k};
        return true;
      }
    } else if (ab) {
      const float D = im.depth[idx];
      const float zi = Z0 + dZ * t_in, zo = Z0 + dZ * t_out;
      if (zo >= D && zi <= D + thick[idx]) {  // the ray is inside this texel's slab
        float th = (D - Z0) / dZ;
        if (th < t_in) th = t_in;
        // A partly covered texel's alpha times the knot's alpha scale (the bake's calibration; 1 where
        // none): the probability the ray is covered there.  Opaque texels stay opaque.
        const double a_eff = ab == 255 ? 1.0 : static_cast<double>(BYTE_ALPHA.v[ab] * alpha_mul);
        if (draw < a_eff) {
          // (th = t_in = tnear: the ray starts inside the slab, as one clipped to the scene's box may.)
          if (!(th >= tnear && th < tfar)) return false;
          const float x = (c0 + dc * th) / halfT - 1.0f, y = 1.0f - (r0 + dr * th) / halfT;
          *out = CardHit{th, v[0], v[1], v[2], x, y, k};  // the normal faces the view's camera
          return true;
        }
      }
    }
    if (t_out >= t1) return false;
    t_in = t_out;
    if (ti < tj) { i += si; ti += ddi; } else { j += sj; tj += ddj; }
    if (i < 0 || i >= T_i || j < 0 || j >= T_i) return false;
  }
  return false;
}


// The two views nearest to direction w (unit) (k2 = k1 when there is one view), and by how much they
// lead: the smaller of the first's dot product over the second's and the second's over the third's
// (-1 with fewer than three views: no lead to trust).
inline void two_nearest_views(const Imposter& im, float wx, float wy, float wz, int* k1, int* k2, float* lead) {
  // As a loop over the views keeping the two largest dot products would (the first of equal ones
  // wins; k2 = k1 for a single view): the largest and the first view that holds it, then the largest
  // of the others and the first view that holds that; then the largest of the rest.
  constexpr float NONE = -std::numeric_limits<float>::infinity();
  alignas(16) float dots[64];
  __m128 best;
  const int groups = view_dots(im, wx, wy, wz, dots, &best);
  *k1 = first_equal(dots, groups, best);
  if (*k1 < 0) *k1 = 0;
  const float c1 = dots[*k1];
  dots[*k1] = NONE;
  auto largest = [&]() {
    __m128 m = _mm_set1_ps(NONE);
    for (int gi = 0; gi < groups; ++gi) m = _mm_max_ps(m, _mm_load_ps(&dots[4 * gi]));
    return lanes_max(m);
  };
  const int k = im.n_views > 1 ? first_equal(dots, groups, largest()) : -1;
  *k2 = k < 0 ? *k1 : k;
  *lead = -1.0f;
  if (k < 0 || im.n_views < 3) return;
  const float c2 = dots[k];
  dots[k] = NONE;
  *lead = std::min(c1 - c2, c2 - _mm_cvtss_f32(largest()));
}

// The two nearest views of the lanes of a packet inside one instance, whose directions are close: those
// of the last direction searched, reused for a direction within ``reach`` of it (largest component
// difference) whenever their lead exceeds 2 (3 reach + 1e-6): a view's exact dot product moves by at
// most 3 x reach between the two directions, and each computed one is within 5e-7 of the exact (three
// float32 products and two sums of unit vectors), so the same two views lead, in the same order.
struct ViewHint {
  bool known = false;
  float w[3] = {0.0f, 0.0f, 0.0f};
  int k1 = 0, k2 = 0;
  float lead = -1.0f;
};

inline void two_nearest_views_hinted(const Imposter& im, float wx, float wy, float wz, int* k1, int* k2, ViewHint* h) {
  if (h->known) {
    const float reach = std::max(std::max(std::fabs(wx - h->w[0]), std::fabs(wy - h->w[1])), std::fabs(wz - h->w[2]));
    if (2.0f * (3.0f * reach + 1e-6f) < h->lead) {
      *k1 = h->k1;
      *k2 = h->k2;
      return;
    }
  }
  float lead;
  two_nearest_views(im, wx, wy, wz, k1, k2, &lead);
  h->known = lead > 0.0f;
  h->w[0] = wx; h->w[1] = wy; h->w[2] = wz;
  h->k1 = *k1; h->k2 = *k2;
  h->lead = lead;
}

// The relief imposter (docs/imposters.md, "Relief"): the ray against the view nearest to it, and where
// that view has nothing, against the second nearest's opaque interior texels (an opaque texel whose 4
// neighbours are opaque too: the inside of a solid surface, never a strut or a leaf's edge), and for a
// ray steeper than halfway from the highest views to straight down, the opposite view's too.  A solid
// object seen between two views shows surfaces that one view saw at a grazing angle or not at all (a
// roof from 25 degrees up, a truck's far side from above); the second view fills them, while thin
// parts, whose coverage only the nearest view gets right, are taken from it alone.
__attribute__((always_inline)) inline bool relief_intersect(const Pack* p, float ox, float oy, float oz, float dx,
                                                            float dy, float dz, float tnear, float tfar,
                                                            uint64_t seed, int64_t instance, CardHit* out,
                                                            ViewHint* hint) {
  const Imposter& im = p->imp;
  const float dd = dx * dx + dy * dy + dz * dz;
  if (!(dd > 0.0f)) return false;
  const float il = 1.0f / std::sqrt(dd);
  // One draw per ray and instance (the card's key): the ray is covered where its draw falls below the
  // alpha of a texel it crosses, so it is covered with the largest alpha on its way, never more (draws
  // per texel would cover a ray that crosses n texels of alpha a with 1 - (1 - a)^n).
  const double draw = hash_uniform3(seed, static_cast<uint64_t>(instance), CARD_KEY);
  int k1, k2;
  two_nearest_views_hinted(im, -dx * il, -dy * il, -dz * il, &k1, &k2, hint);
  CardHit h1, h2;
  const bool far_side = -dy * il > im.far_side_sin;
  int set = 0;
  float alpha_mul = 1.0f;
  if (im.n_sets > 1 || im.alpha_scaled) {  // the knot nearest the ray's elevation (sine of -d's): its slab set
    // and alpha scale
    const float s = -dy * il;
    const int K = static_cast<int>(im.knot_sin.size());
    int kn = 0;
    if (s >= im.knot_sin[K - 1]) {
      kn = K - 1;
    } else if (s > im.knot_sin[0]) {
      int a = 0;
      while (a + 1 < K - 1 && s >= im.knot_sin[a + 1]) ++a;
      const double w = (static_cast<double>(s) - im.knot_sin[a]) / (static_cast<double>(im.knot_sin[a + 1]) - im.knot_sin[a]);
      kn = hash_uniform3(seed, static_cast<uint64_t>(instance), SLAB_KEY) < w ? a + 1 : a;
    }
    set = im.knot_set[kn];
    alpha_mul = im.knot_alpha[kn];
  }
  const bool b1 = relief_view(im, k1, ox, oy, oz, dx, dy, dz, tnear, tfar, draw, &h1, false, set, alpha_mul);
  const bool b2 = k2 != k1 && relief_view(im, k2, ox, oy, oz, dx, dy, dz, tnear, b1 ? h1.t : tfar, draw, &h2, true, set, 1.0f);
  if (b2) { *out = h2; return true; }
  if (b1) { *out = h1; return true; }
  // Seen from high above the highest views (steeper than halfway from them to straight down), the far
  // side of the object (what the nearest views saw least of) is the opposite view's: its opaque
  // interior too.  (From just above the highest views it only adds coverage: every steep row of
  // benchmarks/bench_accuracy.py covered 0.2-2.6 points more with it from 45 degrees on.)
  const int k3 = im.opposite[k1];
  if (far_side && k3 != k1 && k3 != k2 &&
      relief_view(im, k3, ox, oy, oz, dx, dy, dz, tnear, tfar, draw, &h2, true, set, 1.0f)) {
    *out = h2;
    return true;
  }
  return false;
}

// ------------------------------------------------------------------------------------------------
// The proxy: bounds, intersect, occluded
// ------------------------------------------------------------------------------------------------

// Lane i of an N-wide ray (object space) against pack p's imposter: the relief, or the flat card
// (INSTLOD_FLAT_CARDS); the same for intersect and occluded queries.
__attribute__((always_inline)) inline bool imposter_hit(const Pack* p, RTCRayN* ray, unsigned N, unsigned i,
                                                        uint64_t seed, int64_t inst, CardHit* c, ViewHint* hint) {
  const float ox = RTCRayN_org_x(ray, N, i), oy = RTCRayN_org_y(ray, N, i), oz = RTCRayN_org_z(ray, N, i);
  const float dx = RTCRayN_dir_x(ray, N, i), dy = RTCRayN_dir_y(ray, N, i), dz = RTCRayN_dir_z(ray, N, i);
  const float tnear = RTCRayN_tnear(ray, N, i), tfar = RTCRayN_tfar(ray, N, i);
  return p->imp.relief ? relief_intersect(p, ox, oy, oz, dx, dy, dz, tnear, tfar, seed, inst, c, hint)
                       : card_intersect(p, ox, oy, oz, dx, dy, dz, tnear, tfar, seed, inst, c);
}

void proxy_bounds(const RTCBoundsFunctionArguments* a) {
  const Pack* p = static_cast<const Pack*>(a->geometryUserPtr);
  RTCBounds* b = a->bounds_o;
  b->lower_x = p->lo[0]; b->lower_y = p->lo[1]; b->lower_z = p->lo[2];
  b->upper_x = p->hi[0]; b->upper_y = p->hi[1]; b->upper_z = p->hi[2];
  b->align0 = b->align1 = 0.0f;
}

inline void init_nested(QueryCtx* nested, const QueryCtx* outer, int64_t instance) {
  rtcInitRayQueryContext(&nested->base);
  nested->scene = outer->scene;
  nested->seeds = outer->seeds;
  nested->out_level = nullptr;
  nested->out_view = nullptr;
  nested->instance = instance;
}

// A packet of N <= PW lanes, all inside one instance at level L (so they share the level): traced together.
template <unsigned PW>
void nested_packet(const RTCIntersectFunctionNArguments* a, const EmbreeApi& A, const Level* L, RTCIntersectArguments& args,
                   RTCRayN* ray, RTCHitN* hit, unsigned N, unsigned gid, unsigned ip) {
  alignas(64) typename Packet<PW>::RayHit rh;
  alignas(64) int valid[PW];
  for (unsigned i = 0; i < PW; ++i) {
    valid[i] = (i < N && a->valid[i] != 0) ? -1 : 0;
    if (valid[i] == 0) {
      rh.ray.org_x[i] = rh.ray.org_y[i] = rh.ray.org_z[i] = 0.0f;
      rh.ray.dir_x[i] = 0.0f; rh.ray.dir_y[i] = 0.0f; rh.ray.dir_z[i] = 1.0f;
      rh.ray.tnear[i] = 0.0f; rh.ray.tfar[i] = -1.0f; rh.ray.time[i] = 0.0f;
      rh.ray.mask[i] = 0; rh.ray.id[i] = 0; rh.ray.flags[i] = 0;
      rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
      continue;
    }
    rh.ray.org_x[i] = RTCRayN_org_x(ray, N, i); rh.ray.org_y[i] = RTCRayN_org_y(ray, N, i);
    rh.ray.org_z[i] = RTCRayN_org_z(ray, N, i); rh.ray.tnear[i] = RTCRayN_tnear(ray, N, i);
    rh.ray.dir_x[i] = RTCRayN_dir_x(ray, N, i); rh.ray.dir_y[i] = RTCRayN_dir_y(ray, N, i);
    rh.ray.dir_z[i] = RTCRayN_dir_z(ray, N, i); rh.ray.time[i] = 0.0f;
    rh.ray.tfar[i] = RTCRayN_tfar(ray, N, i); rh.ray.mask[i] = 0xFFFFFFFFu;
    rh.ray.id[i] = RTCRayN_id(ray, N, i); rh.ray.flags[i] = 0;
    rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
  }
  Packet<PW>::intersect(A, valid, L->scene, &rh, &args);
  for (unsigned i = 0; i < N; ++i) {
    if (valid[i] == 0 || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) continue;
    RTCRayN_tfar(ray, N, i) = rh.ray.tfar[i];
    RTCHitN_Ng_x(hit, N, i) = rh.hit.Ng_x[i]; RTCHitN_Ng_y(hit, N, i) = rh.hit.Ng_y[i];
    RTCHitN_Ng_z(hit, N, i) = rh.hit.Ng_z[i];
    RTCHitN_u(hit, N, i) = rh.hit.u[i]; RTCHitN_v(hit, N, i) = rh.hit.v[i];
    RTCHitN_primID(hit, N, i) = rh.hit.primID[i];
    RTCHitN_geomID(hit, N, i) = a->geomID;
    RTCHitN_instID(hit, N, i, 0) = gid;
    RTCHitN_instPrimID(hit, N, i, 0) = ip;
  }
}

void proxy_intersect(const RTCIntersectFunctionNArguments* a) {
  const Pack* p = static_cast<const Pack*>(a->geometryUserPtr);
  const QueryCtx* ctx = reinterpret_cast<const QueryCtx*>(a->context);
  const unsigned gid = a->context->instID[0], ip = a->context->instPrimID[0];
  const Group* g = ctx->scene->groups[gid];
  const int lv = g->level[ip];
  if (lv < 0) return;
  const int64_t inst = g->first + ip;
  const unsigned N = a->N;
  RTCRayN* ray = RTCRayHitN_RayN(a->rayhit, N);
  RTCHitN* hit = RTCRayHitN_HitN(a->rayhit, N);
  if (lv >= p->n_levels) {  // the imposter card
    if (!p->has_imp) return;
    ViewHint hint;  // the lanes' directions are close: their nearest views are found once where they agree
    for (unsigned i = 0; i < N; ++i) {
      if (a->valid[i] == 0) continue;
      unsigned rid = RTCRayN_id(ray, N, i);
      CardHit c;
      const bool found = imposter_hit(p, ray, N, i, ctx->seeds[rid], inst, &c, &hint);
      if (!found) continue;
      RTCRayN_tfar(ray, N, i) = c.t;
      RTCHitN_Ng_x(hit, N, i) = c.nx; RTCHitN_Ng_y(hit, N, i) = c.ny; RTCHitN_Ng_z(hit, N, i) = c.nz;
      RTCHitN_u(hit, N, i) = c.x; RTCHitN_v(hit, N, i) = c.y;
      RTCHitN_primID(hit, N, i) = 0;
      RTCHitN_geomID(hit, N, i) = a->geomID;
      RTCHitN_instID(hit, N, i, 0) = gid;
      RTCHitN_instPrimID(hit, N, i, 0) = ip;
      if (ctx->out_view) ctx->out_view[rid] = static_cast<int16_t>(c.view);
    }
    return;
  }
  const Level* L = p->levels[lv];
  if (L == nullptr || L->scene == nullptr) return;
  QueryCtx nested;
  init_nested(&nested, ctx, inst);
  RTCIntersectArguments args;
  rtcInitIntersectArguments(&args);
  args.context = &nested.base;
  const EmbreeApi& A = ctx->scene->dev->api;
  if (N == 1) {
   for (unsigned i = 0; i < N; ++i) {
    if (a->valid[i] == 0) continue;
    alignas(16) RTCRayHit rh;
    rh.ray = RTCRay{RTCRayN_org_x(ray, N, i), RTCRayN_org_y(ray, N, i), RTCRayN_org_z(ray, N, i),
                    RTCRayN_tnear(ray, N, i), RTCRayN_dir_x(ray, N, i), RTCRayN_dir_y(ray, N, i),
                    RTCRayN_dir_z(ray, N, i), 0.0f, RTCRayN_tfar(ray, N, i), 0xFFFFFFFFu, RTCRayN_id(ray, N, i), 0u};
    rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
    A.rtcIntersect1(L->scene, &rh, &args);
    if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) continue;
    RTCRayN_tfar(ray, N, i) = rh.ray.tfar;
    RTCHitN_Ng_x(hit, N, i) = rh.hit.Ng_x; RTCHitN_Ng_y(hit, N, i) = rh.hit.Ng_y; RTCHitN_Ng_z(hit, N, i) = rh.hit.Ng_z;
    RTCHitN_u(hit, N, i) = rh.hit.u; RTCHitN_v(hit, N, i) = rh.hit.v;
    RTCHitN_primID(hit, N, i) = rh.hit.primID;
    RTCHitN_geomID(hit, N, i) = a->geomID;
    RTCHitN_instID(hit, N, i, 0) = gid;
    RTCHitN_instPrimID(hit, N, i, 0) = ip;
   }
   return;
  }
  // A packet: all its lanes are inside this one instance, so they share the level; trace them together,
  // as a packet of the narrowest width that holds them.
  with_width(N <= 4 ? 4 : N <= 8 ? 8 : 16,
             [&](auto pw) { nested_packet<decltype(pw)::value>(a, A, L, args, ray, hit, N, gid, ip); });
}

void proxy_occluded(const RTCOccludedFunctionNArguments* a) {
  const Pack* p = static_cast<const Pack*>(a->geometryUserPtr);
  const QueryCtx* ctx = reinterpret_cast<const QueryCtx*>(a->context);
  const unsigned gid = a->context->instID[0], ip = a->context->instPrimID[0];
  const Group* g = ctx->scene->groups[gid];
  const int lv = g->level[ip];
  if (lv < 0) return;
  const int64_t inst = g->first + ip;
  const unsigned N = a->N;
  RTCRayN* ray = a->ray;
  if (lv >= p->n_levels) {
    if (!p->has_imp) return;
    ViewHint hint;
    for (unsigned i = 0; i < N; ++i) {
      if (a->valid[i] == 0) continue;
      CardHit c;
      unsigned rid = RTCRayN_id(ray, N, i);
      const bool found = imposter_hit(p, ray, N, i, ctx->seeds[rid], inst, &c, &hint);
      if (found) RTCRayN_tfar(ray, N, i) = -std::numeric_limits<float>::infinity();
    }
    return;
  }
  const Level* L = p->levels[lv];
  if (L == nullptr || L->scene == nullptr) return;
  QueryCtx nested;
  init_nested(&nested, ctx, inst);
  RTCOccludedArguments args;
  rtcInitOccludedArguments(&args);
  args.context = &nested.base;
  const EmbreeApi& A = ctx->scene->dev->api;
  for (unsigned i = 0; i < N; ++i) {
    if (a->valid[i] == 0) continue;
    alignas(16) RTCRay r{RTCRayN_org_x(ray, N, i), RTCRayN_org_y(ray, N, i), RTCRayN_org_z(ray, N, i),
                         RTCRayN_tnear(ray, N, i), RTCRayN_dir_x(ray, N, i), RTCRayN_dir_y(ray, N, i),
                         RTCRayN_dir_z(ray, N, i), 0.0f, RTCRayN_tfar(ray, N, i), 0xFFFFFFFFu,
                         RTCRayN_id(ray, N, i), 0u};
    A.rtcOccluded1(L->scene, &r, &args);
    if (r.tfar == -std::numeric_limits<float>::infinity())
      RTCRayN_tfar(ray, N, i) = -std::numeric_limits<float>::infinity();
  }
}

// ------------------------------------------------------------------------------------------------
// Ray batches
// ------------------------------------------------------------------------------------------------

// Outputs of a trace, one entry per ray (numpy arrays owned by Python).
struct Out {
  double* t;        // (n,) inf on a miss
  int32_t* group;   // (n,) -1 miss or terrain
  int64_t* inst;    // (n,) -1 likewise
  int16_t* level;   // (n,)
  int64_t* tri;     // (n,) triangle (terrain: its triangle), 0 on a card, -1 on a miss
  float* u;         // (n,)
  float* v;         // (n,)
  float* ng;        // (n, 3) object space (instances) or world (terrain)
  int16_t* view;    // (n,) the card's view, -1 otherwise
  uint8_t* terrain; // (n,)
  double* ray_o;    // camera rays: (n, 3) the generated world origins ...
  double* ray_d;    // ... and unit directions
};

// A ray's float32 start: advanced (in float64) to where it enters the scene box, so that a ray starting
// far from the scene keeps its precision; ``shift`` is added back to the hit distance.  A ray that misses
// the box (or has tmax <= 0, or is NaN) is not live.
struct Prepared {
  bool live;
  float o[3], d[3], tfar;
  double shift;
};

__attribute__((always_inline)) inline Prepared prepare(const Scene* s, const double* o_world, const double* d, double tmax) {
  // (o_world: (3,) world origin, d: (3,) unit direction.)
  Prepared p;
  p.live = false;
  p.shift = 0.0;
  double o[3] = {o_world[0] - s->origin[0], o_world[1] - s->origin[1], o_world[2] - s->origin[2]};
  if (!(tmax > 0.0)) return p;
  // Near the box (within its own size of it) float32 origins are as precise as the scene's own
  // coordinates: no clipping.  Farther, the ray is advanced to the box first.
  bool near = o[0] >= s->near_lo[0] && o[0] <= s->near_hi[0] && o[1] >= s->near_lo[1] &&
              o[1] <= s->near_hi[1] && o[2] >= s->near_lo[2] && o[2] <= s->near_hi[2];
  bool inside = near;
  double a = 0.0, b = tmax;
  if (!near) {  // clip to the box: the part [a, b] of the ray inside it
    for (int k = 0; k < 3; ++k) {
      if (d[k] == 0.0) {
        if (o[k] < s->lo[k] || o[k] > s->hi[k]) return p;
        continue;
      }
      double inv = 1.0 / d[k];
      double ta = (s->lo[k] - o[k]) * inv, tb = (s->hi[k] - o[k]) * inv;
      if (ta > tb) std::swap(ta, tb);
      if (ta > a) a = ta;
      if (tb < b) b = tb;
      if (a > b) return p;
    }
  }
  for (int k = 0; k < 3; ++k) {
    p.o[k] = static_cast<float>(o[k] + a * d[k]);
    p.d[k] = static_cast<float>(d[k]);
  }
  double far = inside ? tmax : (b - a) * (1.0 + 1e-6) + 1e-30;  // the box exit, with a margin
  p.tfar = far > 3.0e38 ? std::numeric_limits<float>::infinity() : static_cast<float>(far);
  p.shift = a;
  p.live = true;
  return p;
}

// A camera's primary rays, generated here exactly as runtime/camera.py Camera.rays and
// runtime/render.py Stratified compute them (same float64 operations in the same order).
struct CameraRays {
  double pos[3], fwd[3], right[3], up[3];
  int width, height;
  int ortho;
  double t;       // tan(fov_y / 2), or the half height (orthographic)
  double aspect;  // width / height
  double sx, sy;  // 2 / width, 2 / height
  const int64_t* pixels;  // (P,) flat pixel indices
  int samples;            // S rays per pixel (pixel-major)
  int jitter;             // 0: the pixel centre (S == 1); 1: stratified, jittered
  uint64_t jitter_seed;   // 0: the default jitter (render's); else an extra hash key
  const uint64_t* sample_seeds;  // (S,) or nullptr: alpha seeds pixel * S + sample
  double tmax;
  const double* col_x = nullptr;  // (width,) x of each column's centre (the fast path's table)
  const double* row_y = nullptr;  // (height,) y of each row's centre
};

struct Batch {
  const Scene* scene;
  size_t n;
  const double* o;
  const double* d;
  const double* tmax;
  uint64_t* seeds;          // (n,) per-ray alpha seeds (written here for camera rays)
  Out out;
  uint8_t* occluded;        // occlusion queries: (n,) 1 if something lies within tmax
  const CameraRays* cam;    // camera rays instead of o, d, tmax
  int checked = 0;          // given rays: check they are finite and normalise their directions here
  std::atomic<int64_t>* bad = nullptr;  // ... the first ray that is not finite (n: none)
};

// Ray j of a batch: origin (world), unit direction, tmax; camera rays also get their seed written.
__attribute__((always_inline)) inline void get_ray(const Batch& b, size_t j, double o[3], double d[3], double* tmax) {
  if (!b.cam) {
    for (int k = 0; k < 3; ++k) { o[k] = b.o[3 * j + k]; d[k] = b.d[3 * j + k]; }
    *tmax = b.tmax[j];
    if (b.checked) {  // as runtime/trace.py _rays: finite or refused; zero directions are not traced
      double len = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
      if (!(std::isfinite(o[0]) && std::isfinite(o[1]) && std::isfinite(o[2]) && std::isfinite(len)) ||
          std::isnan(*tmax)) {
        int64_t cur = b.bad->load();
        while (static_cast<int64_t>(j) < cur && !b.bad->compare_exchange_weak(cur, static_cast<int64_t>(j))) {}
        *tmax = -1.0;
        return;
      }
      if (len > 0.0) {
        for (int k = 0; k < 3; ++k) d[k] /= len;
      } else {
        *tmax = -1.0;
      }
    }
    return;
  }
  const CameraRays& c = *b.cam;
  const uint32_t S = static_cast<uint32_t>(c.samples);
  const uint32_t jj = static_cast<uint32_t>(j);  // < 2^32 rays a call (checked)
  const uint32_t pi = S == 1 ? jj : jj / S;
  const uint32_t k = S == 1 ? 0u : jj - pi * S;
  const uint32_t px = static_cast<uint32_t>(c.pixels[pi]);  // < 2^30 pixels (32768^2)
  const uint32_t ir = px / static_cast<uint32_t>(c.width);
  const double col = static_cast<double>(px - ir * static_cast<uint32_t>(c.width)), row = static_cast<double>(ir);
  double ox = 0.5, oy = 0.5;
  if (c.jitter && S > 1) {
    const double gx = std::ceil(std::sqrt(static_cast<double>(S)));
    const double gy = std::ceil(static_cast<double>(S) / gx);
    const uint32_t igx = static_cast<uint32_t>(gx);
    const uint64_t p = px;
    double jx, jy;
    if (c.jitter_seed == 0) {
      jx = hash_uniform3(p, k, 0xA11);
      jy = hash_uniform3(p, k, 0xB22);
    } else {
      jx = hash_uniform4(p, k, 0xA11, c.jitter_seed);
      jy = hash_uniform4(p, k, 0xB22, c.jitter_seed);
    }
    ox = (static_cast<double>(k % igx) + jx) / gx;
    oy = (static_cast<double>(k / igx) + jy) / gy;
  }
  // Camera.rays' operations, in its order (reciprocals, not divisions, in both).
  const double x = ((col + ox) * c.sx - 1.0) * c.aspect * c.t;
  const double y = (1.0 - (row + oy) * c.sy) * c.t;
  if (c.ortho) {
    for (int a = 0; a < 3; ++a) { o[a] = c.pos[a] + x * c.right[a] + y * c.up[a]; d[a] = c.fwd[a]; }
  } else {
    const double d0 = c.fwd[0] + x * c.right[0] + y * c.up[0];
    const double d1 = c.fwd[1] + x * c.right[1] + y * c.up[1];
    const double d2 = c.fwd[2] + x * c.right[2] + y * c.up[2];
    const double inv = 1.0 / std::sqrt(d0 * d0 + d1 * d1 + d2 * d2);
    d[0] = d0 * inv; d[1] = d1 * inv; d[2] = d2 * inv;
    o[0] = c.pos[0]; o[1] = c.pos[1]; o[2] = c.pos[2];
  }
  *tmax = c.tmax;
  b.seeds[j] = c.sample_seeds ? static_cast<uint64_t>(px) * 1000003ull + c.sample_seeds[k]
                              : static_cast<uint64_t>(px) * S + k;
  (void)j;
}

inline void miss(const Out& o, size_t j) {
  o.t[j] = std::numeric_limits<double>::infinity();
  o.group[j] = -1;
  o.inst[j] = -1;
  o.level[j] = -1;
  o.tri[j] = -1;
  if (o.u) {
    o.u[j] = 0.0f;
    o.v[j] = 0.0f;
    o.ng[3 * j] = o.ng[3 * j + 1] = o.ng[3 * j + 2] = 0.0f;
  }
  o.view[j] = -1;
  o.terrain[j] = 0;
}

// px / w for a pixel index px < 2^30 and a width w: by a float64 reciprocal and one correction.
inline uint32_t row_of(uint32_t px, uint32_t w, double inv_w) {
  uint32_t r = static_cast<uint32_t>(static_cast<double>(px) * inv_w);
  if (r * w > px) --r;
  else if ((r + 1) * w <= px) ++r;
  return r;
}

template <unsigned PW>
void intersect_range_w(const Batch& b, size_t begin, size_t end) {
  // A local copy: stores through the byte outputs may alias anything, and would reload b's pointers.
  const Out out = b.out;
  const Scene* s = b.scene;
  const EmbreeApi& A = s->dev->api;
  QueryCtx ctx;
  rtcInitRayQueryContext(&ctx.base);
  ctx.scene = s;
  ctx.seeds = b.seeds;
  ctx.out_level = out.level;
  ctx.out_view = out.view;
  ctx.instance = -1;
  RTCIntersectArguments args;
  rtcInitIntersectArguments(&args);
  args.context = &ctx.base;
  alignas(64) typename Packet<PW>::RayHit rh;
  alignas(64) int valid[PW];
  double shift[PW];
  // A perspective camera near the scene: one origin for every ray, no clipping (the fast path).
  const CameraRays* cam = b.cam;
  bool fast = false;
  float cam_o[3] = {0, 0, 0};
  if (cam && !cam->ortho && cam->jitter == 0 && cam->samples == 1 && cam->tmax > 0.0) {
    double o[3] = {cam->pos[0] - s->origin[0], cam->pos[1] - s->origin[1], cam->pos[2] - s->origin[2]};
    fast = o[0] >= s->near_lo[0] && o[0] <= s->near_hi[0] && o[1] >= s->near_lo[1] && o[1] <= s->near_hi[1] &&
           o[2] >= s->near_lo[2] && o[2] <= s->near_hi[2];
    for (int k = 0; k < 3; ++k) cam_o[k] = static_cast<float>(o[k]);
  }
  const float cam_tfar = (cam && cam->tmax > 3.0e38) ? std::numeric_limits<float>::infinity()
                                                     : static_cast<float>(cam ? cam->tmax : 0.0);
  // The fast path's constants: the camera's axes, each column's x and each row's y (Camera.rays'
  // operations, in its order: the same float64 values as per ray), and the packet's fields no trace
  // changes (Embree writes only tfar and the hit).
  const uint32_t W = cam ? static_cast<uint32_t>(cam->width) : 1u;
  const double inv_w = 1.0 / static_cast<double>(W);
  const double* cam_x = cam ? cam->col_x : nullptr;
  const double* cam_y = cam ? cam->row_y : nullptr;
  const uint64_t* seed0 = cam ? cam->sample_seeds : nullptr;
  double f0 = 0, f1 = 0, f2 = 0, r0 = 0, r1 = 0, r2 = 0, u0 = 0, u1 = 0, u2 = 0;
  if (fast) {
    f0 = cam->fwd[0]; f1 = cam->fwd[1]; f2 = cam->fwd[2];
    r0 = cam->right[0]; r1 = cam->right[1]; r2 = cam->right[2];
    u0 = cam->up[0]; u1 = cam->up[1]; u2 = cam->up[2];
    for (unsigned i = 0; i < PW; ++i) {
      rh.ray.org_x[i] = cam_o[0]; rh.ray.org_y[i] = cam_o[1]; rh.ray.org_z[i] = cam_o[2];
      rh.ray.tnear[i] = 0.0f; rh.ray.time[i] = 0.0f;
      rh.ray.mask[i] = 0xFFFFFFFFu; rh.ray.flags[i] = 0;
    }
  }
  for (size_t base = begin; base < end; base += PW) {
    int any = 0;
    const unsigned m = static_cast<unsigned>(end - base < PW ? end - base : PW);
    if (fast) {  // pixel-centre rays, PW at a time: directions in SoA (vectorised), one shared origin
      double xs[PW], ys[PW], d0[PW], d1[PW], d2[PW];
      const int64_t* px16 = cam->pixels + base;
      for (unsigned i = 0; i < PW; ++i) {
        const uint32_t px = static_cast<uint32_t>(px16[i < m ? i : 0]);
        const uint32_t ir = row_of(px, W, inv_w);
        xs[i] = cam_x[px - ir * W];
        ys[i] = cam_y[ir];
      }
      for (unsigned i = 0; i < PW; ++i) {
        d0[i] = f0 + xs[i] * r0 + ys[i] * u0;
        d1[i] = f1 + xs[i] * r1 + ys[i] * u1;
        d2[i] = f2 + xs[i] * r2 + ys[i] * u2;
      }
      for (unsigned i = 0; i < PW; ++i) {
        const double inv = 1.0 / std::sqrt(d0[i] * d0[i] + d1[i] * d1[i] + d2[i] * d2[i]);
        d0[i] *= inv; d1[i] *= inv; d2[i] *= inv;
      }
      for (unsigned i = 0; i < PW; ++i) {
        valid[i] = i < m ? -1 : 0;
        shift[i] = 0.0;
        rh.ray.dir_x[i] = static_cast<float>(d0[i]); rh.ray.dir_y[i] = static_cast<float>(d1[i]);
        rh.ray.dir_z[i] = static_cast<float>(d2[i]);
        rh.ray.tfar[i] = cam_tfar;
        rh.ray.id[i] = static_cast<unsigned>(base + i);
        rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
        rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
      }
      // The seeds as get_ray makes them (one sample: pixel, or pixel 1000003 + seeds[0]).
      uint64_t* seeds = b.seeds + base;
      if (seed0 == nullptr) {
        for (unsigned i = 0; i < m; ++i) seeds[i] = static_cast<uint64_t>(px16[i]);
      } else {
        for (unsigned i = 0; i < m; ++i) seeds[i] = static_cast<uint64_t>(px16[i]) * 1000003ull + *seed0;
      }
      if (out.ray_o) {
        for (unsigned i = 0; i < m; ++i) {
          const size_t j = base + i;
          for (int k = 0; k < 3; ++k) out.ray_o[3 * j + k] = cam->pos[k];
          out.ray_d[3 * j] = d0[i]; out.ray_d[3 * j + 1] = d1[i]; out.ray_d[3 * j + 2] = d2[i];
        }
      }
      any = m > 0;
    }
    for (unsigned i = 0; i < PW && !fast; ++i) {
      size_t j = base + i;
      Prepared p;
      p.live = false;
      if (i < m) {
        double o[3], d[3], tm;
        get_ray(b, j, o, d, &tm);
        p = prepare(s, o, d, tm);
        if (out.ray_o) {  // camera rays: the caller gets them back (for attributes)
          for (int k = 0; k < 3; ++k) { out.ray_o[3 * j + k] = o[k]; out.ray_d[3 * j + k] = d[k]; }
        }
      }
      valid[i] = p.live ? -1 : 0;
      any |= valid[i];
      if (!p.live) continue;
      shift[i] = p.shift;
      rh.ray.org_x[i] = p.o[0]; rh.ray.org_y[i] = p.o[1]; rh.ray.org_z[i] = p.o[2];
      rh.ray.dir_x[i] = p.d[0]; rh.ray.dir_y[i] = p.d[1]; rh.ray.dir_z[i] = p.d[2];
      rh.ray.tnear[i] = 0.0f; rh.ray.time[i] = 0.0f;
      rh.ray.tfar[i] = p.tfar;
      rh.ray.mask[i] = 0xFFFFFFFFu;
      rh.ray.id[i] = static_cast<unsigned>(j);
      rh.ray.flags[i] = 0;
      rh.hit.geomID[i] = RTC_INVALID_GEOMETRY_ID;
      rh.hit.instID[0][i] = RTC_INVALID_GEOMETRY_ID;
    }
    if (any) Packet<PW>::intersect(A, valid, s->top, &rh, &args);
    for (unsigned i = 0; i < m; ++i) {
      size_t j = base + i;
      if (valid[i] == 0 || rh.hit.geomID[i] == RTC_INVALID_GEOMETRY_ID) {
        miss(out, j);
        continue;
      }
      out.t[j] = shift[i] + static_cast<double>(rh.ray.tfar[i]);
      if (out.u) {  // attributes wanted: where on the triangle, and its normal
        out.u[j] = rh.hit.u[i];
        out.v[j] = rh.hit.v[i];
        out.ng[3 * j] = rh.hit.Ng_x[i];
        out.ng[3 * j + 1] = rh.hit.Ng_y[i];
        out.ng[3 * j + 2] = rh.hit.Ng_z[i];
      }
      if (rh.hit.instID[0][i] == RTC_INVALID_GEOMETRY_ID) {  // the terrain (the only non-instance)
        out.terrain[j] = 1;
        out.group[j] = -1;
        out.inst[j] = -1;
        out.tri[j] = rh.hit.primID[i];
        out.level[j] = -1;
        out.view[j] = -1;
      } else {  // the instance's level now; a card's view was written by the callback of this hit
        const unsigned gid = rh.hit.instID[0][i], ip = rh.hit.instPrimID[0][i];
        const Group* g = s->groups[gid];
        const int16_t lv = g->level[ip];
        out.terrain[j] = 0;
        out.group[j] = static_cast<int32_t>(gid);
        out.inst[j] = ip;
        out.tri[j] = rh.hit.primID[i];
        out.level[j] = lv;
        if (lv < g->pack->n_levels) out.view[j] = -1;
      }
    }
  }
}

template <unsigned PW>
void occluded_range_w(const Batch& b, size_t begin, size_t end) {
  const Scene* s = b.scene;
  const EmbreeApi& A = s->dev->api;
  QueryCtx ctx;
  rtcInitRayQueryContext(&ctx.base);
  ctx.scene = s;
  ctx.seeds = b.seeds;
  ctx.out_level = nullptr;
  ctx.out_view = nullptr;
  ctx.instance = -1;
  RTCOccludedArguments args;
  rtcInitOccludedArguments(&args);
  args.context = &ctx.base;
  alignas(64) typename Packet<PW>::Ray r;
  alignas(64) int valid[PW];
  for (size_t base = begin; base < end; base += PW) {
    int any = 0;
    const unsigned m = static_cast<unsigned>(end - base < PW ? end - base : PW);
    for (unsigned i = 0; i < PW; ++i) {
      size_t j = base + i;
      Prepared p;
      p.live = false;
      if (i < m) {
        double o[3], d[3], tm;
        get_ray(b, j, o, d, &tm);
        p = prepare(s, o, d, tm);
      }
      valid[i] = p.live ? -1 : 0;
      any |= valid[i];
      if (!p.live) continue;
      r.org_x[i] = p.o[0]; r.org_y[i] = p.o[1]; r.org_z[i] = p.o[2];
      r.dir_x[i] = p.d[0]; r.dir_y[i] = p.d[1]; r.dir_z[i] = p.d[2];
      r.tnear[i] = 0.0f; r.time[i] = 0.0f; r.tfar[i] = p.tfar;
      r.mask[i] = 0xFFFFFFFFu; r.id[i] = static_cast<unsigned>(j); r.flags[i] = 0;
    }
    if (any) Packet<PW>::occluded(A, valid, s->top, &r, &args);
    for (unsigned i = 0; i < m; ++i)
      b.occluded[base + i] = (valid[i] != 0 && r.tfar[i] == -std::numeric_limits<float>::infinity()) ? 1 : 0;
  }
}

// The ranges at the device's packet width.
void intersect_range(const Batch& b, size_t begin, size_t end) {
  with_width(b.scene->dev->packet, [&](auto pw) { intersect_range_w<decltype(pw)::value>(b, begin, end); });
}

void occluded_range(const Batch& b, size_t begin, size_t end) {
  with_width(b.scene->dev->packet, [&](auto pw) { occluded_range_w<decltype(pw)::value>(b, begin, end); });
}

// Run ``fn(batch, begin, end)`` over [0, n) in chunks shared by ``threads`` threads (the caller is one).
// Denormals are flushed to zero while tracing (Embree's advice); the caller's MXCSR is restored.
template <class Fn>
void parallel(const Batch& b, int threads, Fn fn) {
  const size_t chunk = 256;
  size_t chunks = (b.n + chunk - 1) / chunk;
  if (threads < 1) threads = 1;
  if (static_cast<size_t>(threads) > chunks) threads = static_cast<int>(chunks ? chunks : 1);
  std::atomic<size_t> next{0};
  auto work = [&]() {
    unsigned csr = _mm_getcsr();
    _mm_setcsr(csr | 0x8040);  // FTZ | DAZ
    for (;;) {
      size_t c = next.fetch_add(1);
      if (c >= chunks) break;
      size_t begin = c * chunk, end = begin + chunk < b.n ? begin + chunk : b.n;
      fn(b, begin, end);
    }
    _mm_setcsr(csr);
  };
  std::vector<std::thread> pool;
  pool.reserve(threads - 1);
  for (int k = 1; k < threads; ++k) pool.emplace_back(work);
  work();
  for (auto& t : pool) t.join();
}

RTCScene new_scene(Device* d) {
  RTCScene s = d->api.rtcNewScene(d->dev.dev);
  if (s) d->api.rtcSetSceneBuildQuality(s, RTC_BUILD_QUALITY_MEDIUM);
  return s;
}

}  // namespace

// ==================================================================================================
// The C API (see runtime/native.py for the argument contracts)
// ==================================================================================================

INL_EXPORT const char* inl_last_error() { return t_error.c_str(); }

INL_EXPORT int inl_abi_version() { return 5; }  // runtime/native.py ABI_VERSION

// Open ``lib_path`` (a libembree4), create a device with ``config``, verify the ABI; nullptr on failure.
INL_EXPORT void* inl_device_new(const char* lib_path, const char* config) {
  Device* d = new Device();
  std::string err;
  if (!emb_load(&d->api, lib_path, &err)) { fail(err); delete d; return nullptr; }
  if (!emb_device_create(&d->dev, &d->api, config ? config : "", &err)) { fail(err); delete d; return nullptr; }
  std::string report;
  if (!emb_verify_abi(&d->dev, &report)) {
    fail("the Embree library does not have the layout this build expects:\n" + report);
    emb_device_release(&d->dev);
    delete d;
    return nullptr;
  }
  const char* forced = std::getenv("INSTLOD_PACKET");
  if (forced && (std::strcmp(forced, "4") == 0 || std::strcmp(forced, "8") == 0 || std::strcmp(forced, "16") == 0)) {
    d->packet = static_cast<unsigned>(std::atoi(forced));
  } else {
    const RTCDevice e = d->dev.dev;
    d->packet = d->api.rtcGetDeviceProperty(e, RTC_DEVICE_PROPERTY_NATIVE_RAY16_SUPPORTED) ? 16
                : d->api.rtcGetDeviceProperty(e, RTC_DEVICE_PROPERTY_NATIVE_RAY8_SUPPORTED) ? 8
                : d->api.rtcGetDeviceProperty(e, RTC_DEVICE_PROPERTY_NATIVE_RAY4_SUPPORTED) ? 4 : 16;
  }
  return d;
}

// Rays a packet the device traces (4, 8 or 16).
INL_EXPORT int inl_device_packet(void* dev) { return static_cast<int>(static_cast<Device*>(dev)->packet); }

INL_EXPORT long inl_device_version(void* dev) {
  Device* d = static_cast<Device*>(dev);
  return static_cast<long>(d->api.rtcGetDeviceProperty(d->dev.dev, RTC_DEVICE_PROPERTY_VERSION));
}

// A scene whose float32 frame starts at ``origin`` (3,) world; ``lo``/``hi`` the scene-relative box of
// everything it will hold (rays are clipped to it).
INL_EXPORT void* inl_scene_new(void* dev, const double* origin, const double* lo, const double* hi) {
  Device* d = static_cast<Device*>(dev);
  Scene* s = new Scene();
  s->dev = d;
  s->top = new_scene(d);
  // Built once (levels change without a rebuild): the best build quality pays for itself in every ray.
  if (s->top) d->api.rtcSetSceneBuildQuality(s->top, RTC_BUILD_QUALITY_HIGH);
  double size = 0.0;
  for (int k = 0; k < 3; ++k) {
    s->origin[k] = origin[k]; s->lo[k] = lo[k]; s->hi[k] = hi[k];
    size = std::max(size, hi[k] - lo[k]);
  }
  for (int k = 0; k < 3; ++k) { s->near_lo[k] = lo[k] - size; s->near_hi[k] = hi[k] + size; }
  if (!s->top || check(d, "rtcNewScene") != 0) { delete s; return nullptr; }
  return s;
}

INL_EXPORT void inl_scene_free(void* scene) {
  Scene* s = static_cast<Scene*>(scene);
  if (!s) return;
  const EmbreeApi& A = s->dev->api;
  for (Group* g : s->groups) delete g;  // geometries are owned by the top scene
  for (Pack* p : s->packs) {
    for (Level* L : p->levels) {
      if (L) { if (L->scene) A.rtcReleaseScene(L->scene); delete L; }
    }
    if (p->proxy) A.rtcReleaseScene(p->proxy);
    delete p;
  }
  if (s->top) A.rtcReleaseScene(s->top);
  s->dev->dev.take_errors();
  delete s;
}

// A pack: materials (mode, cutoff, base-colour alpha, texture index or -1), textures' alpha planes, and
// the object-space bounds of everything any level or card of it can show.  Its imposter comes later
// (inl_pack_imposter), when an instance first shows it.
INL_EXPORT int inl_pack_new(void* scene, int n_levels, int n_mats, const int* modes, const float* cutoffs,
                            const float* factor_a, const int* tex_index, int n_tex, const int* tex_w,
                            const int* tex_h, const uint8_t* const* tex_alpha, const float* lo, const float* hi) {
  Scene* s = static_cast<Scene*>(scene);
  const EmbreeApi& A = s->dev->api;
  Pack* p = new Pack();
  p->scene = s;
  p->n_levels = n_levels;
  p->levels.assign(n_levels, nullptr);
  for (int k = 0; k < n_tex; ++k) {
    Texture t;
    t.w = tex_w[k];
    t.h = tex_h[k];
    if (t.w <= 0 || t.h <= 0) { delete p; return fail("a texture of size 0"); }
    t.alpha.assign(tex_alpha[k], tex_alpha[k] + static_cast<size_t>(t.w) * t.h);
    p->tex.push_back(std::move(t));
  }
  for (int m = 0; m < n_mats; ++m) {
    Material mt;
    mt.mode = modes[m];
    mt.cutoff = cutoffs[m];
    mt.factor_a = factor_a[m];
    mt.tex = tex_index[m];
    if (mt.tex >= n_tex) { delete p; return fail("a material names a texture that does not exist"); }
    mt.test = mt.mode != MODE_OPAQUE && (mt.tex >= 0 || mt.factor_a < 1.0f);
    p->mats.push_back(mt);
  }
  for (int k = 0; k < 3; ++k) { p->lo[k] = lo[k]; p->hi[k] = hi[k]; }
  p->proxy = new_scene(s->dev);
  RTCGeometry g = A.rtcNewGeometry(s->dev->dev.dev, RTC_GEOMETRY_TYPE_USER);
  A.rtcSetGeometryUserPrimitiveCount(g, 1);
  A.rtcSetGeometryUserData(g, p);
  A.rtcSetGeometryBoundsFunction(g, proxy_bounds, p);
  A.rtcSetGeometryIntersectFunction(g, proxy_intersect);
  A.rtcSetGeometryOccludedFunction(g, proxy_occluded);
  A.rtcCommitGeometry(g);
  A.rtcAttachGeometry(p->proxy, g);
  A.rtcReleaseGeometry(g);
  A.rtcCommitScene(p->proxy);
  s->packs.push_back(p);
  if (check(s->dev, "creating a pack's proxy") != 0) return -1;
  return static_cast<int>(s->packs.size() - 1);
}

// The imposter of pack ``pack``: tile T, V views (unit vectors toward each view's camera, and each view's
// right and up vectors, (V, 3) float32 each), centre (3,), half extent, texel alpha (V, T, T) uint8.
// ``depth`` (V, T, T) float32 (+inf where alpha is 0) or nullptr: with it, the relief intersection
// (relief_intersect), a texel's slab joined to a deeper 4-neighbour up to ``join_texels`` texels away
// (``join_opaque_texels`` between two opaque texels); without, the flat card (card_intersect).  The
// slab table (the bake's calibration; one knot of scale 1 where none): ``n_knots`` knots, increasing
// sines of elevation ``knot_sin`` and scales ``knot_scale``: at a knot of scale s a partly covered
// texel's own slab is s times its width times its alpha, and its joins min(1, s)^(1/3) times as long;
// ``knot_alpha`` (nullptr: 1 at every knot) what a ray of that knot multiplies the alpha of the nearest
// view's partly covered texels by (format 1.6; the second and opposite views' opaque texels keep theirs).
INL_EXPORT int inl_pack_imposter(void* scene, int pack, int tile, int n_views, const float* views,
                                 const float* right, const float* up, const float* center, float half_extent,
                                 const uint8_t* alpha, const float* depth, float join_texels,
                                 float join_opaque_texels, int n_knots, const float* knot_sin,
                                 const float* knot_scale, const float* knot_alpha) {
  Scene* s = static_cast<Scene*>(scene);
  if (pack < 0 || pack >= static_cast<int>(s->packs.size())) return fail("no such pack");
  if (tile <= 0 || n_views <= 0 || !(half_extent > 0.0f)) return fail("a degenerate imposter");
  if (n_knots < 1 || n_knots > 64) return fail("a slab table of 1 to 64 knots");
  for (int q = 0; q < n_knots; ++q) {
    if (!(knot_scale[q] > 0.0f && knot_scale[q] < 1.0e4f)) return fail("a slab scale out of range");
    if (!(knot_sin[q] >= -1.0f && knot_sin[q] <= 1.0f) || (q > 0 && !(knot_sin[q] > knot_sin[q - 1])))
      return fail("slab knots must have increasing elevations");
    if (knot_alpha != nullptr && !(knot_alpha[q] > 0.0f && knot_alpha[q] < 1.0e4f))
      return fail("an alpha scale out of range");
  }
  std::vector<float> set_scale;  // the distinct scales of the table, one slab set each
  std::vector<int> knot_set(n_knots, 0);
  for (int q = 0; q < n_knots; ++q) {
    int found = -1;
    for (size_t u = 0; u < set_scale.size(); ++u)
      if (set_scale[u] == knot_scale[q]) found = static_cast<int>(u);
    if (found < 0) { found = static_cast<int>(set_scale.size()); set_scale.push_back(knot_scale[q]); }
    knot_set[q] = found;
  }
  Pack* p = s->packs[pack];
  Imposter& im = p->imp;
  im.knot_sin.assign(knot_sin, knot_sin + n_knots);
  im.knot_set = knot_set;
  im.knot_alpha.assign(n_knots, 1.0f);
  im.alpha_scaled = false;
  if (knot_alpha != nullptr) {
    im.knot_alpha.assign(knot_alpha, knot_alpha + n_knots);
    for (int q = 0; q < n_knots; ++q) im.alpha_scaled = im.alpha_scaled || knot_alpha[q] != 1.0f;
  }
  im.n_sets = static_cast<int>(set_scale.size());
  im.tile = tile;
  im.n_views = n_views;
  if (n_views > 64) return fail("more than 64 imposter views");  // nearest_view holds 16 groups of 4
  im.views.assign(views, views + 3 * n_views);
  size_t padded = (static_cast<size_t>(n_views) + 3) / 4 * 4;
  im.vx.assign(padded, 0.0f);
  im.vy.assign(padded, 0.0f);
  im.vz.assign(padded, 0.0f);
  for (size_t k = 0; k < padded; ++k) {  // padding repeats view 0: it never beats the first copy
    size_t q = k < static_cast<size_t>(n_views) ? k : 0;
    im.vx[k] = views[3 * q]; im.vy[k] = views[3 * q + 1]; im.vz[k] = views[3 * q + 2];
  }
  im.right.assign(right, right + 3 * n_views);
  im.up.assign(up, up + 3 * n_views);
  for (int k = 0; k < 3; ++k) im.center[k] = center[k];
  im.half = half_extent;
  im.inv_half = 1.0f / half_extent;
  const size_t per = static_cast<size_t>(tile) * tile;
  im.alpha.assign(alpha, alpha + n_views * per);
  im.relief = depth != nullptr;
  im.opposite.assign(n_views, 0);
  im.top_sin = -1.0f;
  for (int k = 0; k < n_views; ++k) {
    const float* v = &views[3 * k];
    im.top_sin = std::max(im.top_sin, v[1]);
    float best = -2.0f;
    for (int m = 0; m < n_views; ++m) {  // nearest to (-vx, vy, -vz): the other side, same height
      const float* w = &views[3 * m];
      const float c = -v[0] * w[0] + v[1] * w[1] - v[2] * w[2];
      if (c > best) { best = c; im.opposite[k] = m; }
    }
  }
  {
    const double top = std::asin(std::min(1.0, std::max(-1.0, static_cast<double>(im.top_sin))));
    im.far_side_sin = static_cast<float>(std::sin(0.5 * (top + 1.5707963267948966)));
  }
  im.zmin.assign(n_views, std::numeric_limits<float>::infinity());
  im.zmax.assign(n_views, -std::numeric_limits<float>::infinity());
  if (depth) {
    im.depth.assign(depth, depth + n_views * per);
    for (int k = 0; k < n_views; ++k)
      for (size_t q = 0; q < per; ++q) {
        const size_t idx = k * per + q;
        if (!im.alpha[idx]) continue;
        const float z = im.depth[idx];
        if (!std::isfinite(z)) { im.alpha[idx] = 0; continue; }  // no depth: nothing to stand for
        im.zmin[k] = std::min(im.zmin[k], z);
        im.zmax[k] = std::max(im.zmax[k], z);
      }
    // Each texel's slab: as deep as its own width where nothing continues it (a strut of alpha a is a
    // fraction a of a texel wide), and down to its deeper 4-neighbours where the surface goes on (no
    // gaps between the texels of a sloped surface), but not across a step of more than join_texels
    // (join_opaque_texels between two opaque texels): a strut in front of another is not joined to it.
    const float texel = 2.0f * half_extent / static_cast<float>(tile);
    const float cap_full = join_opaque_texels * texel;
    const size_t sper = static_cast<size_t>(n_views) * per;
    im.thick.assign(static_cast<size_t>(im.n_sets) * sper, 0.0f);
    im.solid.assign(sper, 0);
    im.thickness.assign(im.n_sets, 0.0f);
    for (int set = 0; set < im.n_sets; ++set) {
      const float sc = set_scale[set];
      const float cap = join_texels * (sc < 1.0f ? std::cbrt(sc) : 1.0f) * texel;
      float* thick = im.thick.data() + static_cast<size_t>(set) * sper;
      for (int k = 0; k < n_views; ++k)
        for (int j = 0; j < tile; ++j)
          for (int i = 0; i < tile; ++i) {
            const size_t idx = k * per + static_cast<size_t>(j) * tile + i;
            if (!im.alpha[idx]) continue;
            const float D = im.depth[idx];
            // A strut: as deep as it is wide (partly covered texels: times the set's slab scale).
            float t = texel * BYTE_ALPHA.v[im.alpha[idx]];
            if (im.alpha[idx] != 255) t *= sc;
            const int ni[4] = {i - 1, i + 1, i, i}, nj[4] = {j, j, j - 1, j + 1};
            for (int m = 0; m < 4; ++m) {
              if (ni[m] < 0 || ni[m] >= tile || nj[m] < 0 || nj[m] >= tile) continue;
              const size_t n = k * per + static_cast<size_t>(nj[m]) * tile + ni[m];
              if (!im.alpha[n]) continue;
              const float dd = im.depth[n] - D;
              const float c = (im.alpha[idx] == 255 && im.alpha[n] == 255) ? cap_full : cap;
              if (dd > t && dd <= c) t = dd;
            }
            thick[idx] = t;
            im.thickness[set] = std::max(im.thickness[set], t);
            if (set > 0) continue;
            bool all = im.alpha[idx] == 255;
            for (int m = 0; m < 4 && all; ++m)
              all = ni[m] >= 0 && ni[m] < tile && nj[m] >= 0 && nj[m] < tile &&
                    im.alpha[k * per + static_cast<size_t>(nj[m]) * tile + ni[m]] == 255;
            im.solid[idx] = all ? 255 : 0;
          }
    }
    // The rectangles of texels with alpha and of opaque interior texels, per view.
    im.rect_a.assign(4 * static_cast<size_t>(n_views), 0);
    im.rect_s.assign(4 * static_cast<size_t>(n_views), 0);
    for (int k = 0; k < n_views; ++k) {
      int a[4] = {tile, 0, tile, 0}, b[4] = {tile, 0, tile, 0};
      for (int j = 0; j < tile; ++j)
        for (int i = 0; i < tile; ++i) {
          const size_t idx = k * per + static_cast<size_t>(j) * tile + i;
          int* r = im.alpha[idx] ? a : nullptr;
          for (int pass = 0; pass < 2; ++pass) {
            if (r) {
              r[0] = std::min(r[0], i); r[1] = std::max(r[1], i + 1);
              r[2] = std::min(r[2], j); r[3] = std::max(r[3], j + 1);
            }
            r = im.solid[idx] ? b : nullptr;
          }
        }
      for (int m = 0; m < 4; ++m) { im.rect_a[4 * k + m] = a[m]; im.rect_s[4 * k + m] = b[m]; }
    }
    // The planes of solid texels.  Depth is the nearest of a texel's 4 x 4 sub-texel centres (at
    // +-1/8 and +-3/8 of a texel): on a plane of slopes (gi, gj) that is the centre's depth minus
    // 3/8 (|gi| + |gj|), the same for every texel of the plane, so differences between neighbours
    // are the slopes.  A slope takes the mean of the two sides that continue the surface (a step of
    // at most join_opaque_texels), else the one that does; a texel with neither along an axis is no plane.
    im.texel = texel;
    im.plane_reach = 0.0f;
    im.plane_z.assign(n_views * per, 0.0f);
    im.plane_gi.assign(n_views * per, 0.0f);
    im.plane_gj.assign(n_views * per, 0.0f);
    im.plane_ok.assign(n_views * per, 0);
    for (int k = 0; k < n_views; ++k)
      for (int j = 1; j + 1 < tile; ++j)
        for (int i = 1; i + 1 < tile; ++i) {
          const size_t idx = k * per + static_cast<size_t>(j) * tile + i;
          if (!im.solid[idx]) continue;
          const float D = im.depth[idx];
          float g[2];
          bool ok = true;
          for (int a = 0; a < 2 && ok; ++a) {
            const size_t step = a == 0 ? 1 : static_cast<size_t>(tile);
            const float lo = D - im.depth[idx - step], hi = im.depth[idx + step] - D;
            const bool lo_ok = std::fabs(lo) <= cap_full, hi_ok = std::fabs(hi) <= cap_full;
            if (lo_ok && hi_ok) g[a] = 0.5f * (lo + hi);
            else if (lo_ok) g[a] = lo;
            else if (hi_ok) g[a] = hi;
            else ok = false;
          }
          if (!ok) continue;
          im.plane_gi[idx] = g[0];
          im.plane_gj[idx] = g[1];
          im.plane_z[idx] = D + 0.375f * (std::fabs(g[0]) + std::fabs(g[1]));
          im.plane_ok[idx] = 1;
          im.plane_reach = std::max(im.plane_reach, 0.875f * (std::fabs(g[0]) + std::fabs(g[1])));
        }
  }
  if (depth) {
    // The blocks' depth ranges: a texel's hit lies within [depth, depth + thick] (a slab) or, a
    // plane, within half its slopes of the plane's centre depth, up to its slab behind it.
    im.nb = (tile + BLOCK - 1) / BLOCK;
    const size_t nbb = static_cast<size_t>(im.n_sets) * n_views * im.nb * im.nb;
    const float inf = std::numeric_limits<float>::infinity();
    im.bmin_a.assign(nbb, inf); im.bmax_a.assign(nbb, -inf);
    im.bmin_s.assign(nbb, inf); im.bmax_s.assign(nbb, -inf);
    for (int set = 0; set < im.n_sets; ++set) {
      const float* thick = im.thick.data() + static_cast<size_t>(set) * n_views * per;
      for (int k = 0; k < n_views; ++k)
        for (int j = 0; j < tile; ++j)
          for (int i = 0; i < tile; ++i) {
            const size_t idx = k * per + static_cast<size_t>(j) * tile + i;
            if (!im.alpha[idx]) continue;
            float lo = im.depth[idx], hi = im.depth[idx] + thick[idx];
            if (im.plane_ok[idx]) {
              const float half = 0.5f * (std::fabs(im.plane_gi[idx]) + std::fabs(im.plane_gj[idx]));
              lo = std::min(lo, im.plane_z[idx] - half);
              hi = std::max(hi, im.plane_z[idx] + half + std::max(im.texel, thick[idx]));
            }
            const size_t b = ((static_cast<size_t>(set) * n_views + k) * im.nb + (j >> BLOCK_SHIFT)) * im.nb +
                             (i >> BLOCK_SHIFT);
            im.bmin_a[b] = std::min(im.bmin_a[b], lo); im.bmax_a[b] = std::max(im.bmax_a[b], hi);
            if (im.solid[idx]) { im.bmin_s[b] = std::min(im.bmin_s[b], lo); im.bmax_s[b] = std::max(im.bmax_s[b], hi); }
          }
    }
  }
  p->has_imp = true;
  return 0;
}

// Build level ``level`` of pack ``pack``: positions (nv, 3) float32 object space, indices (nt, 3) uint32;
// for the alpha test, uvs (nv, 2) float32 or nullptr and face materials (nt,) uint16.
INL_EXPORT int inl_level_build(void* scene, int pack, int level, const float* positions, size_t nv,
                               const uint32_t* indices, size_t nt, const float* uvs, const uint16_t* face_mat) {
  Scene* s = static_cast<Scene*>(scene);
  const EmbreeApi& A = s->dev->api;
  if (pack < 0 || pack >= static_cast<int>(s->packs.size())) return fail("no such pack");
  Pack* p = s->packs[pack];
  if (level < 0 || level >= p->n_levels) return fail("no such level");
  if (p->levels[level]) return 0;
  Level* L = new Level();
  L->pack = p;
  L->index = level;
  L->triangles = nt;
  L->vertices = nv;
  for (size_t t = 0; t < nt && face_mat; ++t) {
    if (face_mat[t] >= p->mats.size()) { delete L; return fail("a face names a material that does not exist"); }
    if (p->mats[face_mat[t]].test) L->alpha = true;
  }
  L->scene = new_scene(s->dev);
  // Built once per use and traced by every instance at the level: for a large level the best BVH pays
  // (measured: 2,000 masts traced ~8 % faster; the 49,728-triangle tower builds in ~40 ms instead of
  // ~10).  A small one builds in a fraction of a millisecond at medium quality and ~4 ms at high (a
  // 3,080-triangle tree: 0.6 / 4.4 ms), which a camera path pays in the frame that first needs it.
  s->dev->api.rtcSetSceneBuildQuality(L->scene, nt >= HIGH_QUALITY_MIN_TRIANGLES ? RTC_BUILD_QUALITY_HIGH
                                                                              : RTC_BUILD_QUALITY_MEDIUM);
  if (nt > 0 && nv > 0) {
    RTCGeometry g = A.rtcNewGeometry(s->dev->dev.dev, RTC_GEOMETRY_TYPE_TRIANGLE);
    void* vb = A.rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 12, nv);
    void* ib = A.rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, nt);
    if (!vb || !ib) {
      A.rtcReleaseGeometry(g);
      A.rtcReleaseScene(L->scene);
      delete L;
      return check(s->dev, "allocating a level") != 0 ? -1 : fail("cannot allocate a level's buffers");
    }
    std::memcpy(vb, positions, 12 * nv);
    std::memcpy(ib, indices, 12 * nt);
    if (L->alpha) {
      L->indices.assign(indices, indices + 3 * nt);
      if (uvs) L->uvs.assign(uvs, uvs + 2 * nv);
      L->face_mat.assign(face_mat, face_mat + nt);
      A.rtcSetGeometryUserData(g, L);
      A.rtcSetGeometryIntersectFilterFunction(g, level_filter);
      A.rtcSetGeometryOccludedFilterFunction(g, level_filter);
    }
    A.rtcCommitGeometry(g);
    A.rtcAttachGeometry(L->scene, g);
    A.rtcReleaseGeometry(g);
  }
  A.rtcCommitScene(L->scene);
  if (check(s->dev, "building a level") != 0) {
    A.rtcReleaseScene(L->scene);
    delete L;
    return -1;
  }
  p->levels[level] = L;
  return 0;
}

INL_EXPORT int inl_level_release(void* scene, int pack, int level) {
  Scene* s = static_cast<Scene*>(scene);
  if (pack < 0 || pack >= static_cast<int>(s->packs.size())) return fail("no such pack");
  Pack* p = s->packs[pack];
  if (level < 0 || level >= p->n_levels) return fail("no such level");
  Level* L = p->levels[level];
  if (!L) return 0;
  for (Group* g : s->groups) {
    if (g->pack != p) continue;
    if (g->instanced == L->scene) return fail("the level is still instanced");
    for (int16_t x : g->level)
      if (x == level) return fail("the level is still in use");
  }
  p->levels[level] = nullptr;
  if (L->scene) s->dev->api.rtcReleaseScene(L->scene);
  delete L;
  return 0;
}

// An instance group of pack ``pack``: ``n`` object -> scene-frame transforms (n, 12) float32,
// column-major 3x4 ([linear columns x, y, z, translation]); its instances are numbered ``first`` ...
// (global ids for the alpha hash).  Levels start at -1 (nothing).
INL_EXPORT int inl_group_new(void* scene, int pack, size_t n, const float* xfm, int64_t first) {
  Scene* s = static_cast<Scene*>(scene);
  const EmbreeApi& A = s->dev->api;
  if (pack < 0 || pack >= static_cast<int>(s->packs.size())) return fail("no such pack");
  if (s->terrain_id != RTC_INVALID_GEOMETRY_ID) return fail("groups must be added before the terrain");
  if (n > 0xFFFFFFF0u) return fail("too many instances in one group");
  Group* g = new Group();
  g->pack = s->packs[pack];
  g->n = static_cast<uint32_t>(n);
  g->first = first;
  g->level.assign(n, -1);
  unsigned id = static_cast<unsigned>(s->groups.size());
  s->groups.push_back(g);  // ids stay the group's index, empty groups included (they get no geometry)
  if (n == 0) return static_cast<int>(id);
  g->xfm.assign(12 * n + 4, 0.0f);
  std::memcpy(g->xfm.data(), xfm, 48 * n);
  g->ia = A.rtcNewGeometry(s->dev->dev.dev, RTC_GEOMETRY_TYPE_INSTANCE_ARRAY);
  A.rtcSetGeometryInstancedScene(g->ia, g->pack->proxy);
  g->instanced = g->pack->proxy;
  A.rtcSetSharedGeometryBuffer(g->ia, RTC_BUFFER_TYPE_TRANSFORM, 0, RTC_FORMAT_FLOAT3X4_COLUMN_MAJOR, g->xfm.data(),
                               0, 48, n);
  A.rtcCommitGeometry(g->ia);
  A.rtcAttachGeometryByID(s->top, g->ia, id);
  A.rtcReleaseGeometry(g->ia);
  s->dirty = true;
  if (check(s->dev, "creating an instance group") != 0) return -1;
  return static_cast<int>(id);
}

// Set every level of group ``group`` at once: ``levels`` (n,) int16 in -1 .. L (L = the imposter).
// With ``allow_direct`` (static selections: LOD0 everywhere, or levels imposed), when every instance
// then has the same mesh level, the group's instance array instances that level's scene directly
// (Embree's own instancing: no callback per instance a ray enters); otherwise the pack's proxy, whose
// callback reads each instance's level.  Switching between the two re-commits the top level
// (``*top_changed`` = 1); a level change within the proxy's regime rebuilds nothing, so camera-driven
// selections never switch (they stay on the proxy).
INL_EXPORT int inl_group_set_levels(void* scene, int group, const int16_t* levels, int allow_direct,
                                    int* top_changed) {
  Scene* s = static_cast<Scene*>(scene);
  if (group < 0 || group >= static_cast<int>(s->groups.size())) return fail("no such group");
  Group* g = s->groups[group];
  const Pack* p = g->pack;
  bool uniform = g->n > 0;
  for (uint32_t i = 0; i < g->n; ++i) {
    int l = levels[i];
    if (l < -1 || l > p->n_levels || (l == p->n_levels && !p->has_imp))
      return fail("a level out of range for the pack");
    if (l >= 0 && l < p->n_levels && p->levels[l] == nullptr) return fail("a level that is not built");
    if (l != levels[0]) uniform = false;
  }
  std::memcpy(g->level.data(), levels, 2 * static_cast<size_t>(g->n));
  *top_changed = 0;
  if (!g->ia) return 0;
  RTCScene want = p->proxy;
  const char* proxy_only = getenv("INSTLOD_NATIVE_PROXY_ONLY");  // diagnostics: the proxy always
  if (allow_direct && uniform && levels[0] >= 0 && levels[0] < p->n_levels && !(proxy_only && proxy_only[0] == '1'))
    want = p->levels[levels[0]]->scene;
  if (want != g->instanced) {
    const EmbreeApi& A = s->dev->api;
    A.rtcSetGeometryInstancedScene(g->ia, want);
    A.rtcCommitGeometry(g->ia);
    g->instanced = want;
    s->dirty = true;
    *top_changed = 1;
    return check(s->dev, "switching a group's instancing");
  }
  return 0;
}

// The terrain: vertices (nv, 3) float32 in the scene frame, indices (nt, 3) uint32.
INL_EXPORT int inl_terrain(void* scene, const float* verts, size_t nv, const uint32_t* idx, size_t nt) {
  Scene* s = static_cast<Scene*>(scene);
  const EmbreeApi& A = s->dev->api;
  if (s->terrain_id != RTC_INVALID_GEOMETRY_ID) return fail("the scene has a terrain already");
  RTCGeometry g = A.rtcNewGeometry(s->dev->dev.dev, RTC_GEOMETRY_TYPE_TRIANGLE);
  void* vb = A.rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 12, nv);
  void* ib = A.rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, nt);
  if (!vb || !ib) { A.rtcReleaseGeometry(g); return fail("cannot allocate the terrain"); }
  std::memcpy(vb, verts, 12 * nv);
  std::memcpy(ib, idx, 12 * nt);
  A.rtcCommitGeometry(g);
  // The next id after the groups' (Embree keeps a table as long as the largest id: keep ids dense).
  unsigned id = static_cast<unsigned>(s->groups.size());
  A.rtcAttachGeometryByID(s->top, g, id);
  A.rtcReleaseGeometry(g);
  s->terrain_id = id;
  s->dirty = true;
  return check(s->dev, "creating the terrain");
}

INL_EXPORT int inl_commit(void* scene) {
  Scene* s = static_cast<Scene*>(scene);
  if (!s->dirty) return 0;
  s->dev->api.rtcCommitScene(s->top);
  s->dirty = false;
  return check(s->dev, "building the top level");
}

// Nearest hits of ``n`` rays: origins (n, 3) float64 world, unit directions (n, 3) float64, tmax (n,)
// float64 (<= 0 or NaN: the ray is not traced), seeds (n,) uint64 for the alpha rule.
// ``checked``: refuse rays that are not finite (status 2, the first such ray's index in *bad) and
// normalise directions here (zero directions are not traced); else directions must be unit already.
INL_EXPORT int inl_trace(void* scene, size_t n, const double* o, const double* d, const double* tmax,
                         const uint64_t* seeds, int threads, int checked, int64_t* bad, double* t, int32_t* group,
                         int64_t* inst, int16_t* level, int64_t* tri, float* u, float* v, float* ng, int16_t* view,
                         uint8_t* terrain) {
  Scene* s = static_cast<Scene*>(scene);
  if (s->dirty) return fail("the scene was changed and not committed");
  if (n > 0xFFFFFFFFull) return fail("more than 2^32 rays in one call");
  std::atomic<int64_t> first_bad{static_cast<int64_t>(n)};
  Batch b{s, n, o, d, tmax, const_cast<uint64_t*>(seeds),
          Out{t, group, inst, level, tri, u, v, ng, view, terrain, nullptr, nullptr}, nullptr, nullptr, checked,
          &first_bad};
  parallel(b, threads, intersect_range);
  if (first_bad.load() < static_cast<int64_t>(n)) {
    *bad = first_bad.load();
    return 2;
  }
  return check(s->dev, "tracing");
}

// A camera's primary rays for pixels ``pixels`` (P,) int64, ``samples`` each (pixel-major), generated
// here (see CameraRays); ``cam_f64`` = position, forward, right, up (12 float64), then t and aspect;
// ``seeds_out`` (P S,) receives each ray's alpha seed, ``ray_o``/``ray_d`` (P S, 3) the rays.
INL_EXPORT int inl_trace_camera(void* scene, const double* cam_f64, int width, int height, int ortho,
                                size_t n_pixels, const int64_t* pixels, int samples, int jitter,
                                uint64_t jitter_seed, const uint64_t* sample_seeds, double tmax, int threads,
                                uint64_t* seeds_out, double* ray_o, double* ray_d, double* t, int32_t* group,
                                int64_t* inst, int16_t* level, int64_t* tri, float* u, float* v, float* ng,
                                int16_t* view, uint8_t* terrain) {
  Scene* s = static_cast<Scene*>(scene);
  if (s->dirty) return fail("the scene was changed and not committed");
  if (samples < 1 || width < 1 || height < 1) return fail("bad camera or samples");
  size_t n = n_pixels * static_cast<size_t>(samples);
  if (n > 0xFFFFFFFFull) return fail("more than 2^32 rays in one call");
  if (static_cast<uint64_t>(width) * height > (1ull << 30)) return fail("more than 2^30 pixels");
  CameraRays c;
  for (int k = 0; k < 3; ++k) {
    c.pos[k] = cam_f64[k]; c.fwd[k] = cam_f64[3 + k]; c.right[k] = cam_f64[6 + k]; c.up[k] = cam_f64[9 + k];
  }
  c.t = cam_f64[12];
  c.aspect = cam_f64[13];
  c.sx = 2.0 / width;
  c.sy = 2.0 / height;
  c.width = width; c.height = height; c.ortho = ortho;
  c.pixels = pixels; c.samples = samples; c.jitter = jitter; c.jitter_seed = jitter_seed;
  c.sample_seeds = sample_seeds; c.tmax = tmax;
  // Pixel-centre x and y per column and row, as get_ray computes them per ray.
  std::vector<double> col_x(width), row_y(height);
  for (int k = 0; k < width; ++k) col_x[k] = ((static_cast<double>(k) + 0.5) * c.sx - 1.0) * c.aspect * c.t;
  for (int k = 0; k < height; ++k) row_y[k] = (1.0 - (static_cast<double>(k) + 0.5) * c.sy) * c.t;
  c.col_x = col_x.data();
  c.row_y = row_y.data();
  Batch b{s, n, nullptr, nullptr, nullptr, seeds_out,
          Out{t, group, inst, level, tri, u, v, ng, view, terrain, ray_o, ray_d}, nullptr, &c, 0, nullptr};
  parallel(b, threads, intersect_range);
  return check(s->dev, "tracing a camera");
}

INL_EXPORT int inl_occluded(void* scene, size_t n, const double* o, const double* d, const double* tmax,
                            const uint64_t* seeds, int threads, int checked, int64_t* bad, uint8_t* occluded) {
  Scene* s = static_cast<Scene*>(scene);
  if (s->dirty) return fail("the scene was changed and not committed");
  if (n > 0xFFFFFFFFull) return fail("more than 2^32 rays in one call");
  std::atomic<int64_t> first_bad{static_cast<int64_t>(n)};
  Batch b{s, n, o, d, tmax, const_cast<uint64_t*>(seeds), Out{}, occluded, nullptr, checked, &first_bad};
  parallel(b, threads, occluded_range);
  if (first_bad.load() < static_cast<int64_t>(n)) {
    *bad = first_bad.load();
    return 2;
  }
  return check(s->dev, "tracing occlusion");
}

// Bytes Embree-side structures hold, estimated: levels (vertex 12 + index 12 + BVH ~64 per triangle),
// instances (transform 48 + ~80 top-level BVH), the terrain counted by the caller.
INL_EXPORT long inl_scene_bytes(void* scene, long* triangles, long* levels_built) {
  Scene* s = static_cast<Scene*>(scene);
  long bytes = 0, tris = 0, built = 0;
  for (Pack* p : s->packs)
    for (Level* L : p->levels)
      if (L) {
        tris += static_cast<long>(L->triangles);
        built += 1;
        bytes += static_cast<long>(12 * L->vertices + 76 * L->triangles);
        bytes += static_cast<long>(4 * L->indices.size() + 4 * L->uvs.size() + 2 * L->face_mat.size());
      }
  for (Group* g : s->groups) bytes += static_cast<long>(128) * g->n + 2 * g->n;
  *triangles = tris;
  *levels_built = built;
  return bytes;
}

// Level selection for Scene.select (runtime/lod.py: level_rule, level_metric, apply_level_rule), bit
// for bit: the boundaries come from level_rule (float64, a handful); here only what is per instance,
// in numpy's types.  The distance is float32, as Scene.select computes it from the float32 centres
// (cx, cy, cz) and camera (cam, scene frame): ((x - cx)^2 + (y - cy)^2 + (z - cz)^2) summed in that
// order, square-rooted.  The metric x (x_kind): 0 d * inv_s (float32, inv_s numpy's float32 of the
// Python float 1 / s), 1 d * (1 / s[i]) (float32), 2 x_const (float64: orthographic, one scale),
// 3 1 / s[i] (float32: orthographic).  Mesh boundaries compare in float64 (numpy: a float32 array
// against float64 scalars); the imposter thresholds in x's own type (against Python floats, which
// numpy casts to the array's type).  cur: (n,) current levels; none at or above 0 means no hysteresis.
INL_EXPORT int inl_select_levels(size_t n, const float* cx, const float* cy, const float* cz, const float* cam,
                                 int x_kind, float inv_s, const float* scale, double x_const, int on_distance,
                                 int nb, const double* raw, const double* lo, const double* hi,
                                 const int16_t* cur, int n_levels, int imposter, const double* imp_t,
                                 int16_t* out) {
  if (x_kind < 0 || x_kind > 3 || nb < 0 || n_levels < 1 || n_levels > 32766) return fail("bad selection arguments");
  bool has_cur = false;
  for (size_t i = 0; i < n && !has_cur; ++i) has_cur = cur[i] >= 0;
  const bool f64 = x_kind == 2;
  const float t32[3] = {static_cast<float>(imp_t[0]), static_cast<float>(imp_t[1]), static_cast<float>(imp_t[2])};
  const float c0 = cam[0], c1 = cam[1], c2 = cam[2];
  for (size_t i = 0; i < n; ++i) {
    float dx = cx[i] - c0;
    float d2 = dx * dx;
    dx = cy[i] - c1;
    d2 = d2 + dx * dx;
    dx = cz[i] - c2;
    dx = dx * dx;
    d2 = d2 + dx;
    const float d = std::sqrt(d2);
    float x32 = 0.0f;
    switch (x_kind) {
      case 0: x32 = d * inv_s; break;
      case 1: x32 = d * (1.0f / scale[i]); break;
      case 3: x32 = 1.0f / scale[i]; break;
      default: break;
    }
    const double m = on_distance ? static_cast<double>(d) : (f64 ? x_const : static_cast<double>(x32));
    int count = 0;
    for (int k = 0; k < nb; ++k) count += m >= raw[k];
    int lv = count;
    const int c = has_cur ? cur[i] : -1;
    if (has_cur && nb > 0 && c >= 0 && c <= n_levels) {
      int a = 0, b = 0;
      for (int k = 0; k < nb; ++k) { a += m >= lo[k]; b += m >= hi[k]; }
      lv = std::min(std::max(c, a), b);
    }
    if (imposter) {
      const int w = !has_cur ? 0 : c == n_levels ? 1 : c >= 0 ? 2 : 0;
      const bool imp = f64 ? x_const > imp_t[w] : x32 > t32[w];
      if (imp) lv = n_levels;
    }
    out[i] = static_cast<int16_t>(lv);
  }
  return 0;
}

// A pack's quantized meshopt vertex stream decoded and dequantized in one call (runtime/codec.py
// `decode`, whose numpy path gives the same floats bit for bit; the reader has checked the entry:
// count, stride, components, steps and offsets).  decode is meshopt_decodeVertexBuffer of the
// meshoptimizer package's own library.  The stream (src, src_size bytes) holds count vertices of
// stride bytes, comps integers of itemsize bytes each (1, 2 or 4); params: the k steps, then the k
// offsets; out (count, k) float32 gets q[:, j] * step[j] + offset[j]: in float32 arithmetic for itemsize 1 and 2 (two roundings: the
// product, exact for the writer's power-of-two steps, then the sum), in float64 then rounded to
// float32 for itemsize 4, as codec.dequantize computes it.  Returns 0; 1 when the stream does not
// decode (*decode_rc: the decoder's code); 2 when a padding component (past k) is not zero.
typedef int (*inl_vertex_decoder)(void* dst, size_t count, size_t size, const unsigned char* src, size_t src_size);

// One pass: the padding components (past k) OR-ed together, the values written.  K > 0: k known at
// compile time (the usual 2, 3 and 4 columns), else the loop over k.
template <typename Q, int K>
static int dequantize_rows(const unsigned char* raw, size_t count, int comps, int k_rt, const double* step,
                           const double* offset, float* out) {
  const int k = K > 0 ? K : k_rt;
  const Q* q = reinterpret_cast<const Q*>(raw);
  unsigned pad = 0;
  if (sizeof(Q) < 4) {
    float s[64], o[64];
    for (int j = 0; j < k; ++j) { s[j] = static_cast<float>(step[j]); o[j] = static_cast<float>(offset[j]); }
    for (size_t i = 0; i < count; ++i, q += comps, out += k) {
      for (int j = 0; j < k; ++j) {
        const float p = static_cast<float>(q[j]) * s[j];
        out[j] = p + o[j];
      }
      for (int j = k; j < comps; ++j) pad |= q[j];
    }
  } else {
    for (size_t i = 0; i < count; ++i, q += comps, out += k) {
      for (int j = 0; j < k; ++j) {
        const double p = static_cast<double>(q[j]) * step[j];
        out[j] = static_cast<float>(p + offset[j]);
      }
      for (int j = k; j < comps; ++j) pad |= q[j];
    }
  }
  return pad != 0 ? 2 : 0;
}

template <typename Q>
static int dequantize_any(const unsigned char* raw, size_t count, int comps, int k, const double* step,
                          const double* offset, float* out) {
  switch (k) {
    case 2: return dequantize_rows<Q, 2>(raw, count, comps, k, step, offset, out);
    case 3: return dequantize_rows<Q, 3>(raw, count, comps, k, step, offset, out);
    case 4: return dequantize_rows<Q, 4>(raw, count, comps, k, step, offset, out);
    default: return dequantize_rows<Q, 0>(raw, count, comps, k, step, offset, out);
  }
}

INL_EXPORT int inl_decode_quantized(void* decode, const unsigned char* src, size_t src_size, size_t count,
                                    size_t stride, int itemsize, int comps, int k, const double* params,
                                    float* out, int* decode_rc) {
  const double* step = params;
  const double* offset = params + k;
  *decode_rc = 0;
  if (!decode || comps < 1 || comps > 64 || k < 1 || k > comps || (itemsize != 1 && itemsize != 2 && itemsize != 4) ||
      static_cast<size_t>(comps) * itemsize != stride)
    return fail("bad quantized stream arguments");
  std::unique_ptr<unsigned char[]> raw(new (std::nothrow) unsigned char[count * stride + 1]);
  if (!raw) return fail("out of memory decoding a vertex stream");
  const int rc = reinterpret_cast<inl_vertex_decoder>(decode)(raw.get(), count, stride, src, src_size);
  if (rc != 0) {
    *decode_rc = rc;
    return 1;
  }
  switch (itemsize) {
    case 1: return dequantize_any<uint8_t>(raw.get(), count, comps, k, step, offset, out);
    case 2: return dequantize_any<uint16_t>(raw.get(), count, comps, k, step, offset, out);
    default: return dequantize_any<uint32_t>(raw.get(), count, comps, k, step, offset, out);
  }
}

// Provoke an Embree error (a geometry of an unknown type) and report it as every call reports errors:
// the test that Embree's own message reaches Python (tests/test_native.py).
INL_EXPORT int inl_selftest_embree_error(void* dev) {
  Device* d = static_cast<Device*>(dev);
  RTCGeometry g = d->api.rtcNewGeometry(d->dev.dev, static_cast<RTCGeometryType>(999));
  if (g) d->api.rtcReleaseGeometry(g);
  return check(d, "self-test");
}
