// The bounding-volume-hierarchy searches of diffhall/bvh.py as XLA kernels for the
// CPU: the same stackless traversals over the same node table, step for step, with
// the same arithmetic (so the same hits and the same crossings), run over the rays in
// parallel threads. A kernel is called through jax.ffi (diffhall/bvh.py registers
// them); it has no derivatives, as the traversals in JAX have none.
//

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

// the traversals, compiled twice on x86-64: XLA fuses a product and a sum into one
// multiply-add (one rounding) wherever the CPU has the instruction, so the kernels
// must fuse the same ones (and none where it has not), or their roots would round
// otherwise, and a ray through a shared edge could find the other triangle. The
// build turns the compiler's own fusing off (setup.py): MulAdd says where.
namespace common {

constexpr int64_t kSphere = 0;    // rows: centre (3), radius
constexpr int64_t kTriangle = 2;  // rows: v0 (3), e1 (3), e2 (3)
constexpr int64_t kBox = 7;       // a node row: box lo (3), hi (3), split axis

int64_t Width(int64_t kind) { return kind == kSphere ? 4 : 9; }

struct Tree {
  int64_t kind, width, leaf_size, first_leaf, cols;
};

}  // namespace common

namespace {  // internal linkage: the traversals' steps inline into their loops

namespace plain {
using namespace common;

#if defined(__x86_64__)
template <typename T>
T MulAdd(T a, T b, T c) {
  return a * b + c;
}
#else
template <typename T>
T MulAdd(T a, T b, T c) {
  return std::fma(a, b, c);
}
#endif

#include "_search_core.h"
}  // namespace plain

#if defined(__x86_64__)
#pragma GCC push_options
#pragma GCC target("fma")
namespace fused {
using namespace common;

template <typename T>
T MulAdd(T a, T b, T c) {
  return std::fma(a, b, c);
}

#include "_search_core.h"
}  // namespace fused
#pragma GCC pop_options
#endif

}  // namespace

namespace {

using namespace common;

bool Fused() {
#if defined(__x86_64__)
  static const bool fused = __builtin_cpu_supports("fma");
  return fused;
#else
  return false;
#endif
}

// rays [0, n) in chunks that the calling thread and up to one more thread per core
// take in turn (rays that miss everything are cheap, so even runs would not be)
template <typename F>
void ForRays(int64_t n, F&& one) {
  constexpr int64_t kChunk = 256;
  const int64_t chunks = (n + kChunk - 1) / kChunk;
  const int64_t hardware = std::max(1u, std::thread::hardware_concurrency());
  const int64_t threads = std::min(hardware, chunks / 8 + 1);
  std::atomic<int64_t> next{0};
  auto work = [&] {
    for (int64_t c = next++; c < chunks; c = next++)
      for (int64_t r = c * kChunk, end = std::min(n, r + kChunk); r < end; ++r) one(r);
  };
  std::vector<std::thread> helpers;
  for (int64_t k = 1; k < threads; ++k) helpers.emplace_back(work);
  work();
  for (auto& thread : helpers) thread.join();
}

ffi::Error CheckTree(const ffi::AnyBuffer& table, int64_t kind, int64_t leaf_size,
                     int64_t first_leaf, Tree& tree) {
  if (kind != kSphere && kind != kTriangle)
    return ffi::Error::InvalidArgument("diffhall search: unknown primitive kind");
  auto dims = table.dimensions();
  if (dims.size() != 2 || leaf_size < 1 || first_leaf < 1 ||
      dims[0] != 2 * first_leaf || dims[1] != kBox + leaf_size * (Width(kind) + 1))
    return ffi::Error::InvalidArgument("diffhall search: the node table's shape does not "
                                       "match its hierarchy");
  tree = Tree{kind, Width(kind), leaf_size, first_leaf, dims[1]};
  return ffi::Error::Success();
}

template <typename T>
void NearestAll(const Tree& tree, const ffi::AnyBuffer& table, const ffi::AnyBuffer& o,
                const ffi::AnyBuffer& d, const ffi::AnyBuffer& live, T in_plane2,
                ffi::Result<ffi::AnyBuffer>& t, ffi::Result<ffi::Buffer<ffi::S32>>& index) {
  const T* tab = reinterpret_cast<const T*>(table.untyped_data());
  const T* po = reinterpret_cast<const T*>(o.untyped_data());
  const T* pd = reinterpret_cast<const T*>(d.untyped_data());
  const T* pl = reinterpret_cast<const T*>(live.untyped_data());
  T* pt = reinterpret_cast<T*>(t->untyped_data());
  int32_t* pi = index->typed_data();
  const int64_t n = static_cast<int64_t>(index->element_count());
  // a ray that does not exist (live 0) is searched by nobody and hits nothing
  auto dead = [&](int64_t r) {
    if (pl[r] > 0) return false;
    pt[r] = std::numeric_limits<T>::infinity();
    pi[r] = -1;
    return true;
  };
#if defined(__x86_64__)
  if (Fused()) {
    ForRays(n, [&](int64_t r) {
      if (!dead(r)) fused::NearestOne(tree, tab, po + 3 * r, pd + 3 * r, in_plane2, pt[r], pi[r]);
    });
    return;
  }
#endif
  ForRays(n, [&](int64_t r) {
    if (!dead(r)) plain::NearestOne(tree, tab, po + 3 * r, pd + 3 * r, in_plane2, pt[r], pi[r]);
  });
}

ffi::Error Nearest(ffi::AnyBuffer table, ffi::AnyBuffer o, ffi::AnyBuffer d, ffi::AnyBuffer live,
                   ffi::Result<ffi::AnyBuffer> t, ffi::Result<ffi::Buffer<ffi::S32>> index,
                   int64_t kind, int64_t leaf_size, int64_t first_leaf, double in_plane2) {
  Tree tree;
  if (ffi::Error err = CheckTree(table, kind, leaf_size, first_leaf, tree); err.failure())
    return err;
  const size_t n = index->element_count();
  const auto type = table.element_type();
  if (o.element_type() != type || d.element_type() != type || t->element_type() != type ||
      live.element_type() != type || o.element_count() != 3 * n ||
      d.element_count() != 3 * n || t->element_count() != n || live.element_count() != n)
    return ffi::Error::InvalidArgument("diffhall search: rays do not match the table");
  if (type == ffi::DataType::F32)
    NearestAll<float>(tree, table, o, d, live, static_cast<float>(in_plane2), t, index);
  else if (type == ffi::DataType::F64)
    NearestAll<double>(tree, table, o, d, live, in_plane2, t, index);
  else
    return ffi::Error::InvalidArgument("diffhall search: float32 or float64 only");
  return ffi::Error::Success();
}

template <typename T>
void CrossingsAll(const Tree& tree, const ffi::AnyBuffer& table, const ffi::AnyBuffer& o,
                  const ffi::AnyBuffer& d, const ffi::AnyBuffer& t_max,
                  const ffi::AnyBuffer& opaque, T in_plane2,
                  ffi::Result<ffi::AnyBuffer>& counts) {
  const T* tab = reinterpret_cast<const T*>(table.untyped_data());
  const T* po = reinterpret_cast<const T*>(o.untyped_data());
  const T* pd = reinterpret_cast<const T*>(d.untyped_data());
  const T* pm = reinterpret_cast<const T*>(t_max.untyped_data());
  const T* pop = reinterpret_cast<const T*>(opaque.untyped_data());
  T* pc = reinterpret_cast<T*>(counts->untyped_data());
  const int64_t groups = static_cast<int64_t>(opaque.element_count());
  const int64_t n = static_cast<int64_t>(t_max.element_count());
#if defined(__x86_64__)
  if (Fused()) {
    ForRays(n, [&](int64_t r) {
      fused::CrossingsOne(tree, tab, po + 3 * r, pd + 3 * r, pm[r], pop, groups, in_plane2,
                          pc + groups * r);
    });
    return;
  }
#endif
  ForRays(n, [&](int64_t r) {
    plain::CrossingsOne(tree, tab, po + 3 * r, pd + 3 * r, pm[r], pop, groups, in_plane2,
                        pc + groups * r);
  });
}

ffi::Error CrossingCounts(ffi::AnyBuffer table, ffi::AnyBuffer o, ffi::AnyBuffer d,
                          ffi::AnyBuffer t_max, ffi::AnyBuffer opaque,
                          ffi::Result<ffi::AnyBuffer> counts, int64_t kind, int64_t leaf_size,
                          int64_t first_leaf, double in_plane2) {
  Tree tree;
  if (ffi::Error err = CheckTree(table, kind, leaf_size, first_leaf, tree); err.failure())
    return err;
  const size_t n = t_max.element_count();
  const size_t groups = opaque.element_count();
  const auto type = table.element_type();
  for (auto buffer : {&o, &d, &t_max, &opaque})
    if (buffer->element_type() != type)
      return ffi::Error::InvalidArgument("diffhall search: rays do not match the table");
  if (counts->element_type() != type || o.element_count() != 3 * n ||
      d.element_count() != 3 * n || counts->element_count() != n * groups)
    return ffi::Error::InvalidArgument("diffhall search: rays do not match the table");
  if (type == ffi::DataType::F32)
    CrossingsAll<float>(tree, table, o, d, t_max, opaque, static_cast<float>(in_plane2),
                        counts);
  else if (type == ffi::DataType::F64)
    CrossingsAll<double>(tree, table, o, d, t_max, opaque, in_plane2, counts);
  else
    return ffi::Error::InvalidArgument("diffhall search: float32 or float64 only");
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffhallNearest, Nearest,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // node table
                                  .Arg<ffi::AnyBuffer>()  // origins (N, 3)
                                  .Arg<ffi::AnyBuffer>()  // directions (N, 3)
                                  .Arg<ffi::AnyBuffer>()  // live (N,): 0, hits nothing
                                  .Ret<ffi::AnyBuffer>()  // t (N,)
                                  .Ret<ffi::Buffer<ffi::S32>>()  // index (N,)
                                  .Attr<int64_t>("kind")
                                  .Attr<int64_t>("leaf_size")
                                  .Attr<int64_t>("first_leaf")
                                  .Attr<double>("in_plane2"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffhallCrossings, CrossingCounts,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // node table
                                  .Arg<ffi::AnyBuffer>()  // origins (N, 3)
                                  .Arg<ffi::AnyBuffer>()  // directions (N, 3)
                                  .Arg<ffi::AnyBuffer>()  // t_max (N,)
                                  .Arg<ffi::AnyBuffer>()  // opaque (groups,)
                                  .Ret<ffi::AnyBuffer>()  // counts (N, groups)
                                  .Attr<int64_t>("kind")
                                  .Attr<int64_t>("leaf_size")
                                  .Attr<int64_t>("first_leaf")
                                  .Attr<double>("in_plane2"));

static PyModuleDef search_module = {PyModuleDef_HEAD_INIT, "_search",
                                    "diffhall's hierarchy searches as XLA CPU kernels.", -1};

PyMODINIT_FUNC PyInit__search(void) {
  PyObject* module = PyModule_Create(&search_module);
  if (module == nullptr) return nullptr;
  const std::pair<const char*, void*> kernels[] = {
      {"nearest", reinterpret_cast<void*>(DiffhallNearest)},
      {"crossings", reinterpret_cast<void*>(DiffhallCrossings)}};
  for (const auto& [name, fn] : kernels) {
    PyObject* capsule = PyCapsule_New(fn, nullptr, nullptr);
    if (capsule == nullptr || PyModule_AddObject(module, name, capsule) < 0) {
      Py_XDECREF(capsule);
      Py_DECREF(module);
      return nullptr;
    }
  }
  return module;
}
