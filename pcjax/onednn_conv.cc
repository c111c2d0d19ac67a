// 2-D convolution forward, backward-data and backward-weights through oneDNN, as XLA FFI handlers for the CPU.
//
// Built by pcjax.onednn on first use (g++ -shared against jaxlib's FFI headers and -ldnnl); nothing else includes it.
// Layouts as pcjax.nn: activations NHWC, kernels HWIO; symmetric zero padding and one stride for both axes. Every
// operand of one call has one type, float32 or bfloat16; bfloat16 calls accumulate in float32 inside oneDNN and round
// the result to bfloat16 (the weight gradient too), as torch's CPU autocast does.
// Activations stay NHWC (no reorder); the kernel is reordered to whatever layout oneDNN picks for the shape (and the
// weight gradient back to HWIO). Primitives are built once per (kind, shapes, stride, padding) and kept.
//
// Every primitive takes its scratchpad from us (scratchpad_mode::user, one buffer for the process): with oneDNN's
// own ("library") scratchpads, the implementations that use its global scratchpad (x64:gemm:jit, picked for
// small channel counts) keep it in thread-local storage of the thread that built the primitive, and XLA runs a
// handler on whichever of its threads is free, so a primitive built on one thread and run on another wrote
// through another thread's (smaller or missing) scratchpad: heap corruption or a segfault (tests/test_onednn.py).
#include <algorithm>
#include <array>
#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using Tag = dnnl::memory::format_tag;

namespace {

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

// oneDNN's logical dimensions of one convolution: src/dst N,C,H,W; weights O,I,H,W; and the operands' one type.
struct Geometry {
  memory::dims src, weights, dst, strides, padding;
  memory::data_type type;
};

ffi::Unexpected<ffi::Error> Invalid(const char* message) {
  return ffi::Unexpected<ffi::Error>(ffi::Error::InvalidArgument(std::string("pcjax onednn conv: ") + message));
}

// x (N, H, W, C_in), w (kH, kW, C_in, C_out), y (N, H', W', C_out) in pcjax's order; checks they fit together and
// share one type, float32 or bfloat16.
ffi::ErrorOr<Geometry> MakeGeometry(const ffi::AnyBuffer& xb, const ffi::AnyBuffer& wb, const ffi::AnyBuffer& yb,
                                    int64_t stride, int64_t padding) {
  const auto type = xb.element_type();
  if (wb.element_type() != type || yb.element_type() != type)
    return Invalid("operands must share one type (float32 or bfloat16)");
  if (type != ffi::DataType::F32 && type != ffi::DataType::BF16) return Invalid("operands must be float32 or bfloat16");
  auto x = xb.dimensions(), w = wb.dimensions(), y = yb.dimensions();
  if (x.size() != 4 || w.size() != 4 || y.size() != 4)
    return Invalid("operands must be rank 4 (NHWC, HWIO, NHWC)");
  if (stride < 1 || padding < 0) return Invalid("stride >= 1, padding >= 0");
  // oneDNN's strided 1x1 weight gradient writes past its workspace when C_in is below its channel block (oneDNN
  // issue #6035; measured on 2.6.3 with AVX-512: C_in 1-15, 2+ threads): pcjax.onednn.conv2d slices those first.
  if (w[0] == 1 && w[1] == 1 && stride > 1)
    return Invalid("1x1 kernels with stride > 1 are not run (oneDNN issue #6035): pass the strided pixels, stride 1");
  for (int axis = 1; axis <= 2; ++axis) {
    int64_t out = (x[axis] + 2 * padding - w[axis - 1]) / stride + 1;
    if (x[axis] + 2 * padding < w[axis - 1] || out != y[axis])
      return Invalid("output spatial size does not match input, kernel, stride and padding");
  }
  if (x[0] != y[0] || x[3] != w[2] || w[3] != y[3])
    return Invalid("batch or channel sizes do not match");
  const auto dnnl_type = type == ffi::DataType::F32 ? memory::data_type::f32 : memory::data_type::bf16;
  return Geometry{{x[0], x[3], x[1], x[2]}, {w[3], w[2], w[0], w[1]}, {y[0], y[3], y[1], y[2]}, {stride, stride},
                  {padding, padding}, dnnl_type};
}

memory::desc Activations(const Geometry& g, const memory::dims& dims) {
  return memory::desc(dims, g.type, Tag::nhwc);
}
memory::desc AnyWeights(const Geometry& g) { return memory::desc(g.weights, g.type, Tag::any); }
memory::desc HwioWeights(const Geometry& g) { return memory::desc(g.weights, g.type, Tag::hwio); }

// Every primitive here takes a user scratchpad (see the top of the file).
dnnl::primitive_attr UserScratchpad() {
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  return attr;
}

// The primitive descriptors, in the oneDNN 2.x (operation descriptor) or 3.x (direct) API.
dnnl::convolution_forward::primitive_desc ForwardPd(const Geometry& g) {
  const auto prop = dnnl::prop_kind::forward_training;
  const auto algo = dnnl::algorithm::convolution_direct;
#if DNNL_VERSION_MAJOR >= 3
  return {Engine(),  prop,      algo,     Activations(g, g.src), AnyWeights(g), Activations(g, g.dst), g.strides,
          g.padding, g.padding, UserScratchpad()};
#else
  dnnl::convolution_forward::desc d(prop, algo, Activations(g, g.src), AnyWeights(g), Activations(g, g.dst), g.strides,
                                    g.padding, g.padding);
  return {d, UserScratchpad(), Engine()};
#endif
}

// Backward-data and backward-weights take the same arguments: Primitive is convolution_backward_data or _weights.
template <typename Primitive>
typename Primitive::primitive_desc BackwardPd(const Geometry& g) {
  const auto algo = dnnl::algorithm::convolution_direct;
#if DNNL_VERSION_MAJOR >= 3
  return {Engine(),  algo,         Activations(g, g.src), AnyWeights(g),   Activations(g, g.dst), g.strides, g.padding,
          g.padding, ForwardPd(g), UserScratchpad()};
#else
  typename Primitive::desc d(algo, Activations(g, g.src), AnyWeights(g), Activations(g, g.dst), g.strides, g.padding,
                             g.padding);
  return {d, UserScratchpad(), Engine(), ForwardPd(g)};
#endif
}

// A built primitive, the kernel layout it wants, the reorder between that layout and HWIO, and a buffer for the
// kernel (or its gradient) in that layout (the last two empty when the layout is HWIO), and the scratchpads the
// convolution and the reorder need. The buffer is allocated once and reused by every call: calls run one at a time
// (Run), and allocating it per call made the process's memory drift upwards over long inference runs
// (tests/test_mcap.py).
struct Compiled {
  dnnl::primitive conv;
  memory::desc weights, conv_scratchpad, reorder_scratchpad;
  dnnl::reorder weights_reorder;
  memory kernel;
  bool needs_reorder;
};

enum class Kind { kForward, kBackwardData, kBackwardWeights };

template <typename Primitive, typename Pd>
std::shared_ptr<Compiled> Build(const Pd& pd, const memory::desc& weights, const Geometry& g, bool to_hwio) {
  auto c = std::make_shared<Compiled>();
  c->conv = Primitive(pd);
  c->weights = weights;
  c->conv_scratchpad = pd.scratchpad_desc();
  c->needs_reorder = weights != HwioWeights(g);
  if (c->needs_reorder) {
    memory::desc from = to_hwio ? weights : HwioWeights(g), to = to_hwio ? HwioWeights(g) : weights;
    dnnl::reorder::primitive_desc reorder_pd(Engine(), from, Engine(), to, UserScratchpad());
    c->weights_reorder = dnnl::reorder(reorder_pd);
    c->reorder_scratchpad = reorder_pd.scratchpad_desc();
    c->kernel = memory(weights, Engine());
  }
  return c;
}

// The cached primitive for (kind, g), built on first use. Only called inside Run, under its lock.
std::shared_ptr<Compiled> Lookup(Kind kind, const Geometry& g) {
  static std::map<std::array<int64_t, 13>, std::shared_ptr<Compiled>> cache;
  std::array<int64_t, 13> key{static_cast<int64_t>(kind), g.src[0],     g.src[1],     g.src[2],     g.src[3],
                              g.dst[1],                   g.dst[2],     g.dst[3],     g.weights[2], g.weights[3],
                              g.strides[0],               g.padding[0], static_cast<int64_t>(g.type)};
  auto found = cache.find(key);
  if (found != cache.end()) return found->second;
  std::shared_ptr<Compiled> c;
  if (kind == Kind::kForward) {
    auto pd = ForwardPd(g);
    c = Build<dnnl::convolution_forward>(pd, pd.weights_desc(), g, false);
  } else if (kind == Kind::kBackwardData) {
    auto pd = BackwardPd<dnnl::convolution_backward_data>(g);
    c = Build<dnnl::convolution_backward_data>(pd, pd.weights_desc(), g, false);
  } else {
    auto pd = BackwardPd<dnnl::convolution_backward_weights>(g);
    c = Build<dnnl::convolution_backward_weights>(pd, pd.diff_weights_desc(), g, true);
  }
  cache.emplace(key, c);
  return c;
}

// The lock Run holds: one oneDNN call at a time per process.
// XLA runs independent operations concurrently (the two gradients of one convolution; one thread per device with
// several CPU devices), but each oneDNN call already spreads over every core through OpenMP, and two at once are
// unsafe: in the build of oneDNN measured (Debian's 2.6, OpenMP) concurrent calls deadlocked in the weight
// gradient's thread barrier and corrupted each other's results (tests/test_onednn.py).
// (The lock lives outside the template: a static inside it would be one lock per handler.)
std::mutex& OneAtATime() {
  static std::mutex mutex;
  return mutex;
}

// The process's one scratchpad buffer (64-byte aligned), grown to what `c`'s convolution and reorder need; it
// stays at the largest size asked for. Called by Run, once per call before anything runs: calls run one at a time,
// and the reorder and the convolution of one call run in order on one stream.
void* ScratchpadFor(const Compiled& c) {
  static std::unique_ptr<std::byte[]> buffer;
  static size_t capacity = 0;
  constexpr size_t kAlign = 64;
  size_t needed = std::max(c.conv_scratchpad.get_size(), c.reorder_scratchpad.get_size()) + kAlign;
  if (needed > capacity) {
    buffer.reset(new std::byte[needed]);
    capacity = needed;
  }
  auto address = reinterpret_cast<std::uintptr_t>(buffer.get());
  return reinterpret_cast<void*>((address + kAlign - 1) / kAlign * kAlign);
}

// Runs `body(c, scratchpad, stream)` with the primitive for (kind, g) and the process's scratchpad, on a fresh
// stream, and turns oneDNN's exceptions into FFI errors.
template <typename Body>
ffi::Error Run(Kind kind, const Geometry& g, Body body) {
  std::lock_guard<std::mutex> lock(OneAtATime());
  try {
    dnnl::stream stream(Engine());
    auto c = Lookup(kind, g);
    body(*c, ScratchpadFor(*c), stream);
    stream.wait();
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("pcjax onednn conv: oneDNN: ") + e.what());
  }
  return ffi::Error::Success();
}

// Reorders `from` into `to` with c's weight reorder.
void ReorderWeights(Compiled& c, const memory& from, const memory& to, void* scratchpad, dnnl::stream& stream) {
  memory scratch(c.reorder_scratchpad, Engine(), scratchpad);
  c.weights_reorder.execute(stream, {{DNNL_ARG_FROM, from}, {DNNL_ARG_TO, to}, {DNNL_ARG_SCRATCHPAD, scratch}});
}

// The kernel `w` (HWIO) in the layout `c` wants: `w` itself, or a reordered copy in c.kernel.
memory KernelFor(Compiled& c, const Geometry& g, void* w, void* scratchpad, dnnl::stream& stream) {
  memory hwio(HwioWeights(g), Engine(), w);
  if (!c.needs_reorder) return hwio;
  ReorderWeights(c, hwio, c.kernel, scratchpad, stream);
  return c.kernel;
}

ffi::Error Forward(const ffi::AnyBuffer& x, const ffi::AnyBuffer& w, ffi::Result<ffi::AnyBuffer> y, int64_t stride,
                   int64_t padding) {
  auto g = MakeGeometry(x, w, *y, stride, padding);
  if (g.has_error()) return g.error();
  return Run(Kind::kForward, *g, [&](Compiled& c, void* scratchpad, dnnl::stream& stream) {
    memory kernel = KernelFor(c, *g, w.untyped_data(), scratchpad, stream);
    memory src(Activations(*g, g->src), Engine(), x.untyped_data());
    memory dst(Activations(*g, g->dst), Engine(), y->untyped_data());
    memory scratch(c.conv_scratchpad, Engine(), scratchpad);
    c.conv.execute(stream, {{DNNL_ARG_SRC, src},
                             {DNNL_ARG_WEIGHTS, kernel},
                             {DNNL_ARG_DST, dst},
                             {DNNL_ARG_SCRATCHPAD, scratch}});
  });
}

ffi::Error BackwardData(const ffi::AnyBuffer& dy, const ffi::AnyBuffer& w, ffi::Result<ffi::AnyBuffer> dx,
                        int64_t stride, int64_t padding) {
  auto g = MakeGeometry(*dx, w, dy, stride, padding);
  if (g.has_error()) return g.error();
  return Run(Kind::kBackwardData, *g, [&](Compiled& c, void* scratchpad, dnnl::stream& stream) {
    memory kernel = KernelFor(c, *g, w.untyped_data(), scratchpad, stream);
    memory diff_dst(Activations(*g, g->dst), Engine(), dy.untyped_data());
    memory diff_src(Activations(*g, g->src), Engine(), dx->untyped_data());
    memory scratch(c.conv_scratchpad, Engine(), scratchpad);
    c.conv.execute(stream, {{DNNL_ARG_DIFF_DST, diff_dst},
                             {DNNL_ARG_WEIGHTS, kernel},
                             {DNNL_ARG_DIFF_SRC, diff_src},
                             {DNNL_ARG_SCRATCHPAD, scratch}});
  });
}

ffi::Error BackwardWeights(const ffi::AnyBuffer& x, const ffi::AnyBuffer& dy, ffi::Result<ffi::AnyBuffer> dw,
                           int64_t stride, int64_t padding) {
  auto g = MakeGeometry(x, *dw, dy, stride, padding);
  if (g.has_error()) return g.error();
  return Run(Kind::kBackwardWeights, *g, [&](Compiled& c, void* scratchpad, dnnl::stream& stream) {
    memory hwio(HwioWeights(*g), Engine(), dw->untyped_data());
    memory diff_weights = c.needs_reorder ? c.kernel : hwio;
    memory src(Activations(*g, g->src), Engine(), x.untyped_data());
    memory diff_dst(Activations(*g, g->dst), Engine(), dy.untyped_data());
    memory scratch(c.conv_scratchpad, Engine(), scratchpad);
    c.conv.execute(stream, {{DNNL_ARG_SRC, src},
                             {DNNL_ARG_DIFF_DST, diff_dst},
                             {DNNL_ARG_DIFF_WEIGHTS, diff_weights},
                             {DNNL_ARG_SCRATCHPAD, scratch}});
    if (c.needs_reorder) ReorderWeights(c, diff_weights, hwio, scratchpad, stream);
  });
}

}  // namespace

#define PCJAX_CONV_BINDING              \
  ffi::Ffi::Bind()                      \
      .Arg<ffi::AnyBuffer>()            \
      .Arg<ffi::AnyBuffer>()            \
      .Ret<ffi::AnyBuffer>()            \
      .Attr<int64_t>("stride")          \
      .Attr<int64_t>("padding")

XLA_FFI_DEFINE_HANDLER_SYMBOL(PcjaxConvForward, Forward, PCJAX_CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(PcjaxConvBackwardData, BackwardData, PCJAX_CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(PcjaxConvBackwardWeights, BackwardWeights, PCJAX_CONV_BINDING);

// The oneDNN version this library was built against, as major * 10000 + minor * 100 + patch.
extern "C" int pcjax_onednn_version() {
  const dnnl_version_t* v = dnnl_version();
  return v->major * 10000 + v->minor * 100 + v->patch;
}
