// Closed-form beam loads (bpmjax.core.beams._closed_form_loads) as an XLA FFI CPU kernel.
//
// One fused loop over the beams: the kinematics, the breakage measure and damage update, the
// energy and the hand-written reverse pass of beams._closed_form_loads, the same formulas in
// the same order, with the forces and torques added to the particles as each beam is done.
// atan2 is the polynomial of beams._atan2 (the same coefficients); sin a and 1 - cos a of the
// end rotations come from the end's own (s, d) (sin a = s/r, 1 - cos a = s^2/(r (r + d))), as
// the float64 closed form has them, in float32 too: no sin, cos or atan2 from libm.  exp (the
// soft and straight_through damage steps) is libm's.
//
// Layout: blocks of kBlock beams; the particles' quaternions and positions are gathered into
// the block first, then one loop over the block (straight-line code, vectorised by the compiler)
// computes every beam's loads of weight 1 and its breakage measure, then a scalar loop updates
// the damage, weights the loads by 1 - damage and adds them to the particles.
// Threads: the beams are cut into ranges of kChunk beams taken in turn by the calling thread and
// the tasks it puts on XLA's intra-op thread pool (threads - 1 of them); each worker adds into its
// own (N, 6) buffer, summed at the end.  Batches (vmap, "expand_dims"): an operand's leading
// dimension is the batch or 1 (shared by every member); the members run one after the other.
// Python.h first (it sets feature macros the standard headers read): only for the empty module init at the end.
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kBlock = 64;  // beams per vectorised block

enum Mode : int32_t { kOff = 0, kHard = 1, kSoft = 2, kStraightThrough = 3 };

template <typename T>
struct Args {
  const T *pos, *quat, *damage, *axis_i, *axis_j, *perp_i, *perp_j, *L0, *axial, *bending, *torsion, *eps_th,
      *ang_th;
  const int32_t *bi, *bj;
  T tau;
  int32_t mode;
  T twist_flag;  // 1 where the twist counts in the breakage angle, else 0
  T* damage_out;
};

}  // namespace

// The kernel, compiled for the baseline instruction set and (x86-64, GCC) again for AVX2, chosen
// when the kernel runs by what the CPU supports (no -march=native: the library is built once and
// may run on another machine).  -ffp-contract=off (setup.py) keeps a*b+c two roundings, as XLA:CPU
// computes the closed form, so no FMA in either build.
namespace base {
#include "beam_kernel.h"
}  // namespace base

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define BPMJAX_HAVE_AVX2 1
#pragma GCC push_options
#pragma GCC target("avx2")
namespace avx2 {
#include "beam_kernel.h"
}  // namespace avx2
#pragma GCC pop_options
#endif

namespace {

constexpr int64_t kChunk = 4096;  // beams a worker takes at a time

template <typename T>
using RangeFn = double (*)(const Args<T>&, int64_t, int64_t, T*);

template <typename T>
RangeFn<T> pick_kernel() {
#ifdef BPMJAX_HAVE_AVX2
  if (std::getenv("BPMJAX_NATIVE_ISA") == nullptr || std::strcmp(std::getenv("BPMJAX_NATIVE_ISA"), "base") != 0) {
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx2")) return &avx2::beam_range<T>;
  }
#endif
  return &base::beam_range<T>;
}

// Which build runs: 1 AVX2, 0 baseline (exported for the Python side's report).
extern "C" int BpmjaxBeamLoadsIsa() {
#ifdef BPMJAX_HAVE_AVX2
  return pick_kernel<double>() == &avx2::beam_range<double> ? 1 : 0;
#else
  return 0;
#endif
}

// One member's beams over the calling thread and up to threads - 1 pool tasks.  Workers take
// chunks of beams from a shared counter; the first chunk a worker takes gives it a slot (its own
// accumulator).  The caller waits until every chunk is done; a task that starts later finds no
// chunk and returns, touching only the shared state it holds.
template <typename T>
struct Job {
  const Args<T>* a = nullptr;
  RangeFn<T> range = nullptr;
  int64_t n_part = 0, n_beams = 0, n_chunks = 0;
  std::atomic<int64_t> next_chunk{0}, next_slot{0};
  std::vector<std::vector<T>>* acc = nullptr;
  std::vector<double>* energy = nullptr;
  std::mutex mu;
  std::condition_variable cv;
  int64_t done = 0;

  void drain() {
    int64_t slot = -1;
    for (int64_t c; (c = next_chunk.fetch_add(1)) < n_chunks;) {
      if (slot < 0) {
        slot = next_slot.fetch_add(1);
        (*acc)[slot].assign(static_cast<size_t>(n_part) * 6, T(0));
      }
      int64_t lo = c * kChunk, hi = std::min(n_beams, lo + kChunk);
      (*energy)[slot] += range(*a, lo, hi, (*acc)[slot].data());
      std::lock_guard<std::mutex> lock(mu);
      if (++done == n_chunks) cv.notify_all();
    }
  }
};

template <typename T>
void one_member(const Args<T>& a, RangeFn<T> range, int64_t n_part, int64_t n_beams, T* force, T* torque,
                T* energy_out, ffi::ThreadPool* pool, int64_t threads) {
  int64_t n_chunks = std::max<int64_t>(1, (n_beams + kChunk - 1) / kChunk);
  int64_t workers = std::max<int64_t>(1, std::min(threads, n_chunks));
  std::vector<std::vector<T>> acc(workers);
  std::vector<double> energy(workers, 0.0);
  auto job = std::make_shared<Job<T>>();
  job->a = &a;
  job->range = range;
  job->n_part = n_part;
  job->n_beams = n_beams;
  job->n_chunks = n_beams > 0 ? n_chunks : 0;
  job->acc = &acc;
  job->energy = &energy;
  for (int64_t k = 1; k < workers; ++k) pool->Schedule([job] { job->drain(); });
  job->drain();
  {
    std::unique_lock<std::mutex> lock(job->mu);
    job->cv.wait(lock, [&] { return job->done == job->n_chunks; });
  }
  int64_t used = std::min<int64_t>(job->next_slot.load(), workers);
  double e = 0.0;
  for (int64_t w = 0; w < used; ++w) e += energy[w];
  *energy_out = static_cast<T>(e);
  for (int64_t k = 0; k < n_part; ++k) {
    T s[6] = {0, 0, 0, 0, 0, 0};
    for (int64_t w = 0; w < used; ++w) {
      const T* src = acc[w].data() + k * 6;
      for (int m = 0; m < 6; ++m) s[m] += src[m];
    }
    force[3 * k] = s[0]; force[3 * k + 1] = s[1]; force[3 * k + 2] = s[2];
    torque[3 * k] = s[3]; torque[3 * k + 1] = s[4]; torque[3 * k + 2] = s[5];
  }
}

// An operand's start for batch member m: its leading dimension is the batch (stride = one
// member's size) or absent or 1 (stride 0, every member reads the same); nullptr when neither.
template <typename B>
auto member(const B& buf, size_t base, int64_t n_batch, int64_t m) -> decltype(buf.typed_data()) {
  size_t count = buf.element_count();
  if (count == base) return buf.typed_data();
  if (count == base * static_cast<size_t>(n_batch)) return buf.typed_data() + m * base;
  return nullptr;
}

template <ffi::DataType DT>
ffi::Error impl(ffi::ThreadPool pool, ffi::Buffer<DT> pos, ffi::Buffer<DT> quat, ffi::Buffer<DT> damage,
                ffi::Buffer<ffi::S32> bi, ffi::Buffer<ffi::S32> bj, ffi::Buffer<DT> axis_i, ffi::Buffer<DT> axis_j,
                ffi::Buffer<DT> perp_i, ffi::Buffer<DT> perp_j, ffi::Buffer<DT> L0, ffi::Buffer<DT> axial,
                ffi::Buffer<DT> bending, ffi::Buffer<DT> torsion, ffi::Buffer<DT> eps_th, ffi::Buffer<DT> ang_th,
                ffi::Buffer<DT> tau, int32_t mode, bool twist_in_angle, int64_t threads,
                ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> torque, ffi::ResultBuffer<DT> damage_out,
                ffi::ResultBuffer<DT> energy) {
  using T = ffi::NativeType<DT>;
  static const RangeFn<T> range = pick_kernel<T>();
  auto fd = force->dimensions();
  auto dd = damage_out->dimensions();
  if (fd.size() < 2 || fd.back() != 3 || dd.size() < 1) return ffi::Error::InvalidArgument("bad output shapes");
  const size_t n_part = static_cast<size_t>(fd[fd.size() - 2]), n_beams = static_cast<size_t>(dd.back());
  const int64_t n_batch = n_beams > 0 ? static_cast<int64_t>(damage_out->element_count() / n_beams)
                                      : static_cast<int64_t>(energy->element_count());
  if (mode < kOff || mode > kStraightThrough) return ffi::Error::InvalidArgument("unknown breakage mode");
  if (threads <= 0) threads = std::max<int64_t>(1, pool.num_threads());
  for (int64_t m = 0; m < n_batch; ++m) {
    Args<T> a;
    a.pos = member(pos, n_part * 3, n_batch, m);
    a.quat = member(quat, n_part * 4, n_batch, m);
    a.damage = member(damage, n_beams, n_batch, m);
    a.bi = member(bi, n_beams, n_batch, m);
    a.bj = member(bj, n_beams, n_batch, m);
    a.axis_i = member(axis_i, n_beams * 3, n_batch, m);
    a.axis_j = member(axis_j, n_beams * 3, n_batch, m);
    a.perp_i = member(perp_i, n_beams * 3, n_batch, m);
    a.perp_j = member(perp_j, n_beams * 3, n_batch, m);
    a.L0 = member(L0, n_beams, n_batch, m);
    a.axial = member(axial, n_beams, n_batch, m);
    a.bending = member(bending, n_beams, n_batch, m);
    a.torsion = member(torsion, n_beams, n_batch, m);
    a.eps_th = member(eps_th, n_beams, n_batch, m);
    a.ang_th = member(ang_th, n_beams, n_batch, m);
    const T* tau_m = member(tau, 1, n_batch, m);
    if (!a.pos || !a.quat || !a.damage || !a.bi || !a.bj || !a.axis_i || !a.axis_j || !a.perp_i || !a.perp_j ||
        !a.L0 || !a.axial || !a.bending || !a.torsion || !a.eps_th || !a.ang_th || !tau_m)
      return ffi::Error::InvalidArgument("an operand's shape matches neither one member nor the batch");
    a.tau = *tau_m;
    a.mode = mode;
    a.twist_flag = twist_in_angle ? T(1) : T(0);
    a.damage_out = damage_out->typed_data() + m * n_beams;
    one_member(a, range, static_cast<int64_t>(n_part), static_cast<int64_t>(n_beams),
               force->typed_data() + m * n_part * 3, torque->typed_data() + m * n_part * 3, energy->typed_data() + m,
               &pool, threads);
  }
  return ffi::Error::Success();
}

template <ffi::DataType DT>
auto binding() {
  return ffi::Ffi::Bind()
      .Ctx<ffi::ThreadPool>()
      .template Arg<ffi::Buffer<DT>>()        // position (N, 3)
      .template Arg<ffi::Buffer<DT>>()        // quaternion (N, 4), (w, x, y, z)
      .template Arg<ffi::Buffer<DT>>()        // damage (B,)
      .template Arg<ffi::Buffer<ffi::S32>>()  // beam_i (B,)
      .template Arg<ffi::Buffer<ffi::S32>>()  // beam_j (B,)
      .template Arg<ffi::Buffer<DT>>()        // axis_i (B, 3)
      .template Arg<ffi::Buffer<DT>>()        // axis_j (B, 3)
      .template Arg<ffi::Buffer<DT>>()        // perp_i (B, 3)
      .template Arg<ffi::Buffer<DT>>()        // perp_j (B, 3)
      .template Arg<ffi::Buffer<DT>>()        // length0 (B,)
      .template Arg<ffi::Buffer<DT>>()        // axial stiffness E A / L0 (B,)
      .template Arg<ffi::Buffer<DT>>()        // bending E I / L0 (B,)
      .template Arg<ffi::Buffer<DT>>()        // torsion G J / L0 (B,)
      .template Arg<ffi::Buffer<DT>>()        // strain threshold (B,)
      .template Arg<ffi::Buffer<DT>>()        // angle threshold (B,)
      .template Arg<ffi::Buffer<DT>>()        // soft temperature ()
      .template Attr<int32_t>("mode")         // Mode
      .template Attr<bool>("twist_in_angle")
      .template Attr<int64_t>("threads")      // 0: the intra-op pool's size
      .template Ret<ffi::Buffer<DT>>()        // force (N, 3)
      .template Ret<ffi::Buffer<DT>>()        // torque (N, 3)
      .template Ret<ffi::Buffer<DT>>()        // damage (B,)
      .template Ret<ffi::Buffer<DT>>();       // energy ()
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(BpmjaxBeamLoadsF32, impl<ffi::F32>, binding<ffi::F32>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(BpmjaxBeamLoadsF64, impl<ffi::F64>, binding<ffi::F64>());

// An empty Python module, so that tools that import every module of the package (pkgutil.walk_packages,
// pytest's and documentation tools' collection; tests/test_layout.py) can import this file, which they find by
// its extension-module name.  bpmjax itself loads the library with ctypes (bpmjax/native/__init__.py) and never
// uses the module.
static struct PyModuleDef beam_loads_module = {
    PyModuleDef_HEAD_INIT, "_beam_loads",
    "The native beam-load kernel (XLA FFI handlers), loaded with ctypes by bpmjax.native; no Python API.", -1,
    nullptr, nullptr, nullptr, nullptr, nullptr};

PyMODINIT_FUNC PyInit__beam_loads(void) { return PyModule_Create(&beam_loads_module); }
