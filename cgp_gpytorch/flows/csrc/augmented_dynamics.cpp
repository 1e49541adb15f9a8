// The augmented CNF dynamics of a small ConcatSquash net in plain loops over blocks of points.
//
// The same function and hand-written backward pass as cgp_gpytorch/flows/fused.py (whose
// docstring has the equations; the names here follow it), for CPU tensors. A 3 x 8 net on a
// few hundred points is some sixty tensor operations per evaluation, each a few microseconds of
// dispatch for a few hundred flops; here one evaluation is one call. The points are independent
// and are taken kBlock at a time, every intermediate stored as [features][kBlock], so that the
// innermost loops run over the block's points (built with -O3 -march=native, gcc vectorises
// them; the helpers below take restrict pointers and runtime trip counts where it would not
// otherwise). A block's intermediates live in a small workspace that stays in the L1 cache; the
// backward pass recomputes them block by block (faster than keeping every block's from the
// forward pass, measured) and accumulates the parameters' gradients per lane, summed once after
// the last block. Loaded on demand by
// cgp_gpytorch/flows/native.py.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

// the activation ids of native.py's _ACTIVATION_IDS
enum Activation { kSilu = 0, kTanh = 1, kSoftplus = 2, kRelu = 3, kElu = 4 };

struct ActivationSpec {
  int64_t kind;
  double beta, threshold, alpha;
};

// exp(x) in plain arithmetic, so that loops over it vectorise (std::exp is an opaque call):
// x = k ln 2 + r with |r| <= ln 2 / 2 (Cody-Waite, ln 2 split in two), exp(r) by its Taylor
// series in Horner form (to r^7 in float, r^12 in double: relative error below 1e-7 and 1e-15;
// the coefficients 1/i! are constants, so no division), 2^k by the exponent bits. x is clamped
// where exp over- or underflows.
constexpr double kInverseFactorials[13] = {
    1.0, 1.0, 1.0 / 2, 1.0 / 6, 1.0 / 24, 1.0 / 120, 1.0 / 720, 1.0 / 5040, 1.0 / 40320,
    1.0 / 362880, 1.0 / 3628800, 1.0 / 39916800, 1.0 / 479001600};

template <typename T>
struct ExpConstants;
template <>
struct ExpConstants<float> {
  using Int = int32_t;
  static constexpr int kTerms = 7, kMantissa = 23, kBias = 127;
  static constexpr float kLow = -87.0f, kHigh = 88.0f;
  static constexpr float kShifter = 12582912.0f;  // 1.5 * 2^23: x + it - it rounds x to an integer
};
template <>
struct ExpConstants<double> {
  using Int = int64_t;
  static constexpr int kTerms = 12, kMantissa = 52, kBias = 1023;
  static constexpr double kLow = -708.0, kHigh = 709.0;
  static constexpr double kShifter = 6755399441055744.0;  // 1.5 * 2^52
};

// no branches and no inner loop left after unrolling: a loop over points that calls this vectorises
template <typename T>
inline T fast_exp(T x) {
  using C = ExpConstants<T>;
  using Int = typename C::Int;
  x = std::min(std::max(x, T(C::kLow)), T(C::kHigh));
  const T k = (x * T(1.4426950408889634) + T(C::kShifter)) - T(C::kShifter);  // round(x / ln 2)
  const T r = (x - k * T(0.693145751953125)) - k * T(1.428606820309417232e-6);
  T p = T(kInverseFactorials[C::kTerms]);
#pragma GCC unroll 16
  for (int i = C::kTerms - 1; i >= 0; --i) p = p * r + T(kInverseFactorials[i]);
  const Int bits = (static_cast<Int>(k) + C::kBias) << C::kMantissa;
  T scale;
  std::memcpy(&scale, &bits, sizeof(T));
  return p * scale;
}

template <typename T>
inline T sigmoid(T x) {
  return T(1) / (T(1) + fast_exp(-x));
}

// sigma(x) into y, sigma'(x) into d (activations.py's value_and_derivative), for the activations
// other than silu (whose loops are silu_block and silu_adjoint_block)
template <typename T>
inline void activate(const ActivationSpec& a, T x, T& y, T& d) {
  switch (a.kind) {
    case kTanh:
      y = std::tanh(x);
      d = T(1) - y * y;
      return;
    case kSoftplus: {
      const T bx = T(a.beta) * x;
      if (bx > T(a.threshold)) {
        y = x;
        d = T(1);
      } else {
        y = std::log1p(std::exp(bx)) / T(a.beta);
        d = sigmoid(bx);
      }
      return;
    }
    case kRelu:
      y = x > T(0) ? x : T(0);
      d = x > T(0) ? T(1) : T(0);
      return;
    default:  // elu
      if (x > T(0)) {
        y = x;
        d = T(1);
      } else {
        y = T(a.alpha) * std::expm1(x);
        d = y + T(a.alpha);
      }
  }
}

// sigma''(x) given y = sigma(x) and d = sigma'(x) (activations.py's second_derivative), for the
// activations other than silu
template <typename T>
inline T second_derivative(const ActivationSpec& a, T x, T y, T d) {
  switch (a.kind) {
    case kTanh:
      return T(-2) * y * d;
    case kSoftplus:
      return T(a.beta) * d * (T(1) - d);
    case kRelu:
      return T(0);
    default:
      return x > T(0) ? T(0) : d;
  }
}


constexpr int64_t kBlock = 8;  // points per block (one AVX register of floats)

// The elementwise steps of a layer's forward pass as functions of restrict pointers, the form in
// which the compiler vectorises their loops (with fast_exp inlined).

// gate <- sigmoid(gate), z <- a gate + z, over n values (on entry gate holds the gate's
// pre-activation, z the shift)
template <typename T>
void gate_block(const T* __restrict a, T* __restrict gate, T* __restrict z, int64_t n) {
  for (int64_t q = 0; q < n; ++q) {
    const T g = sigmoid(gate[q]);
    gate[q] = g;
    z[q] = a[q] * g + z[q];
  }
}

// y = silu(z), d = silu'(z), s = sigmoid(z), m = gate d, over n values
template <typename T>
void silu_block(const T* __restrict z, const T* __restrict gate, T* __restrict y,
                T* __restrict d, T* __restrict s, T* __restrict m, int64_t n) {
  for (int64_t q = 0; q < n; ++q) {
    const T sg = sigmoid(z[q]), yq = z[q] * sg, dq = sg + yq - yq * sg;
    s[q] = sg;
    y[q] = yq;
    d[q] = dq;
    m[q] = gate[q] * dq;
  }
}

// y [n_out][kBlock] = x [n_in][kBlock] W (+ bias), with W's entry (i, o) at w[i * s_in + o * s_out]
// (W^T [in, out] itself: s_in = out, s_out = 1; its transpose: s_in = 1, s_out = out). Four
// outputs at a time, so that four independent chains of multiply-adds are in flight.
template <typename T>
void matvec_block(const T* __restrict x, const T* __restrict w, int64_t s_in, int64_t s_out,
                  int64_t n_in, int64_t n_out, const T* __restrict bias, T* __restrict y) {
  constexpr int64_t B = kBlock;
  int64_t o = 0;
  for (; o + 4 <= n_out; o += 4) {
    T a0[B], a1[B], a2[B], a3[B];
    for (int64_t p = 0; p < B; ++p) {
      a0[p] = bias ? bias[o] : T(0);
      a1[p] = bias ? bias[o + 1] : T(0);
      a2[p] = bias ? bias[o + 2] : T(0);
      a3[p] = bias ? bias[o + 3] : T(0);
    }
    for (int64_t i = 0; i < n_in; ++i) {
      const T* xi = x + i * B;
      const T* wi = w + i * s_in + o * s_out;
      const T w0 = wi[0], w1 = wi[s_out], w2 = wi[2 * s_out], w3 = wi[3 * s_out];
      for (int64_t p = 0; p < B; ++p) {
        a0[p] += xi[p] * w0;
        a1[p] += xi[p] * w1;
        a2[p] += xi[p] * w2;
        a3[p] += xi[p] * w3;
      }
    }
    for (int64_t p = 0; p < B; ++p) {
      y[o * B + p] = a0[p];
      y[(o + 1) * B + p] = a1[p];
      y[(o + 2) * B + p] = a2[p];
      y[(o + 3) * B + p] = a3[p];
    }
  }
  for (; o < n_out; ++o) {
    T acc[B];
    for (int64_t p = 0; p < B; ++p) acc[p] = bias ? bias[o] : T(0);
    for (int64_t i = 0; i < n_in; ++i) {
      const T wio = w[i * s_in + o * s_out];
      for (int64_t p = 0; p < B; ++p) acc[p] += x[i * B + p] * wio;
    }
    for (int64_t p = 0; p < B; ++p) y[o * B + p] = acc[p];
  }
}

// lanes [n_x][n_g][kBlock] += x [n_x][kBlock] (outer) g [n_g][kBlock], point by point: a weight's
// gradient, kept per lane and summed over the lanes once per call
template <typename T>
void outer_accumulate(const T* __restrict x, const T* __restrict g, int64_t n_x, int64_t n_g,
                      T* __restrict lanes) {
  constexpr int64_t B = kBlock;
  for (int64_t i = 0; i < n_x; ++i) {
    const T* xi = x + i * B;
    T* li = lanes + i * n_g * B;
    for (int64_t o = 0; o < n_g; ++o)
      for (int64_t p = 0; p < B; ++p) li[o * B + p] += xi[p] * g[o * B + p];
  }
}

// lanes [n] += g [n]
template <typename T>
void accumulate(const T* __restrict g, int64_t n, T* __restrict lanes) {
  for (int64_t q = 0; q < n; ++q) lanes[q] += g[q];
}

// The adjoints of a hidden silu layer's elementwise steps (m = gate silu'(z), y = silu(z),
// z = a gate + shift, gate = sigmoid(.)), over n values: from grad_h (of y) and grad_m to
// grad_a, grad_p (of the gate's pre-activation) and grad_z
template <typename T>
void silu_adjoint_block(const T* __restrict grad_h, const T* __restrict grad_m,
                        const T* __restrict a, const T* __restrict gate, const T* __restrict z,
                        const T* __restrict y, const T* __restrict d, const T* __restrict s,
                        T* __restrict grad_a, T* __restrict grad_p, T* __restrict grad_z,
                        int64_t n) {
  for (int64_t q = 0; q < n; ++q) {
    // silu''(z) = s (1 - s) (z - 2 y + 2)
    const T second = (s[q] - s[q] * s[q]) * (z[q] - T(2) * y[q] + T(2));
    const T gz = grad_h[q] * d[q] + grad_m[q] * gate[q] * second;
    const T gs = grad_m[q] * d[q] + gz * a[q];
    grad_a[q] = gz * gate[q];
    grad_p[q] = gs * (gate[q] - gate[q] * gate[q]);
    grad_z[q] = gz;
  }
}

template <typename T>
struct Layer {
  const T* w;         // W^T [in, out]
  const T* bias;      // [out]
  const T* gate_c;    // [N, out], or [out] when gate_c_shared
  const T* gate_t;    // [out]
  const T* shift_c;   // [N, out] or nullptr
  const T* shift_t;   // [out]
  bool gate_c_shared;
  int64_t in, out;
  // offsets of this layer's intermediates in a block's workspace, each [features][kBlock]
  int64_t h, a, gate, z, y, d, s, m, u, v;
};

// The net, bound to one call's inputs, with the workspace layout of one block of points.
template <typename T>
struct Net {
  std::vector<Layer<T>> layers;
  int64_t dim, tangents, workspace, u_out, max_width;
  bool exact;
  ActivationSpec activation;

  Net(const std::vector<torch::Tensor>& params, int64_t n_points, int64_t dim_, bool exact_,
      ActivationSpec act)
      : dim(dim_), tangents(exact_ ? dim_ : 1), exact(exact_), activation(act) {
    TORCH_CHECK(params.size() % 6 == 0, "augmented_dynamics: 6 tensors per layer expected");
    int64_t offset = 0, in = dim;
    max_width = dim;
    for (size_t k = 0; k < params.size(); k += 6) {
      Layer<T> L;
      const auto& w = params[k];
      TORCH_CHECK(w.dim() == 2 && w.size(0) == in, "augmented_dynamics: layer widths do not chain");
      L.in = in;
      L.out = w.size(1);
      L.w = w.data_ptr<T>();
      L.bias = params[k + 1].data_ptr<T>();
      const auto& gate_c = params[k + 2];
      const auto& shift_c = params[k + 4];
      TORCH_CHECK((gate_c.dim() == 1 && gate_c.size(0) == L.out) ||
                      (gate_c.dim() == 2 && gate_c.size(0) == n_points && gate_c.size(1) == L.out),
                  "augmented_dynamics: a gate's condition term must be [N, out] or [out]");
      TORCH_CHECK(!shift_c.numel() ||
                      (shift_c.dim() == 2 && shift_c.size(0) == n_points && shift_c.size(1) == L.out),
                  "augmented_dynamics: a shift's condition term must be [N, out]");
      L.gate_c = params[k + 2].data_ptr<T>();
      L.gate_c_shared = params[k + 2].dim() == 1;
      L.gate_t = params[k + 3].data_ptr<T>();
      L.shift_c = params[k + 4].numel() ? params[k + 4].data_ptr<T>() : nullptr;
      L.shift_t = params[k + 5].data_ptr<T>();
      const int64_t b = kBlock;
      if (layers.empty()) {  // the state; a later layer's input is its predecessor's output y
        L.h = offset;
        offset += L.in * b;
      } else {
        L.h = layers.back().y;
      }
      L.a = offset;
      L.gate = offset + L.out * b;
      L.z = offset + 2 * L.out * b;
      L.y = offset + 3 * L.out * b;
      L.d = offset + 4 * L.out * b;
      L.s = offset + 5 * L.out * b;
      L.m = offset + 6 * L.out * b;
      offset += 7 * L.out * b;
      L.u = offset;
      offset += tangents * L.in * b;
      L.v = offset;
      offset += tangents * L.out * b;
      layers.push_back(L);
      in = L.out;
      max_width = std::max(max_width, L.out);
    }
    TORCH_CHECK(in == dim, "augmented_dynamics: the last layer must have the state's width");
    u_out = offset;
    workspace = offset + tangents * dim * kBlock;
  }

  // The forward pass of the points n0 .. n0 + count - 1 (count <= kBlock; the block's other
  // lanes compute on zeros and are never read). Afterwards g is ws + layers.back().y and
  // u [tangents][D][kBlock] ws + u_out.
  void forward(int64_t n0, int64_t count, T t, const T* l, const T* noise, T* ws) const {
    constexpr int64_t B = kBlock;
    const size_t last = layers.size() - 1;
    // layer 0's input, and its tangents for Hutchinson (the probe)
    T* h0 = ws + layers[0].h;
    T* u0 = ws + layers[0].u;
    for (int64_t i = 0; i < dim; ++i) {
      for (int64_t p = 0; p < B; ++p) {
        h0[i * B + p] = p < count ? l[(n0 + p) * dim + i] : T(0);
        if (!exact) u0[i * B + p] = p < count ? noise[(n0 + p) * dim + i] : T(0);
      }
    }
    for (size_t k = 0; k < layers.size(); ++k) {
      const Layer<T>& L = layers[k];
      const int64_t in = L.in, out = L.out;
      T* __restrict h = ws + L.h;
      T* __restrict a = ws + L.a;
      T* __restrict gate = ws + L.gate;
      T* __restrict z = ws + L.z;
      T* __restrict y = ws + L.y;
      T* __restrict d = ws + L.d;
      T* __restrict sa = ws + L.s;
      T* __restrict m = ws + L.m;
      T* __restrict u_in = ws + L.u;
      T* __restrict v = ws + L.v;
      matvec_block(h, L.w, out, 1, in, out, L.bias, a);
      for (int64_t o = 0; o < out; ++o) {
        // the gate's pre-activation and the shift, for gate_block
        const T gt = t * L.gate_t[o], st = t * L.shift_t[o];
        for (int64_t p = 0; p < B; ++p) {
          const int64_t n = p < count ? n0 + p : n0;
          gate[o * B + p] = (L.gate_c_shared ? L.gate_c[o] : L.gate_c[n * out + o]) + gt;
          z[o * B + p] = (L.shift_c ? L.shift_c[n * out + o] : T(0)) + st;
        }
      }
      const int64_t n_out = out * B;
      gate_block(a, gate, z, n_out);
      if (k == last) {
        for (int64_t q = 0; q < n_out; ++q) {
          y[q] = z[q];
          d[q] = T(0);
          sa[q] = T(0);
          m[q] = gate[q];
        }
      } else if (activation.kind == kSilu) {
        silu_block(z, gate, y, d, sa, m, n_out);
      } else {
        for (int64_t q = 0; q < n_out; ++q) {
          activate(activation, z[q], y[q], d[q]);
          m[q] = gate[q] * d[q];
        }
      }
      // v = u_in W^T (W^T itself for the identity tangents of the exact trace); u_out = v * m
      T* __restrict u_next = k == last ? ws + u_out : ws + layers[k + 1].u;
      for (int64_t j = 0; j < tangents; ++j) {
        T* vj = v + j * out * B;
        if (k == 0 && exact) {
          for (int64_t o = 0; o < out; ++o)
            for (int64_t p = 0; p < B; ++p) vj[o * B + p] = L.w[j * out + o];
        } else {
          matvec_block(u_in + j * in * B, L.w, out, 1, in, out, static_cast<const T*>(nullptr), vj);
        }
        T* uj = u_next + j * out * B;
        for (int64_t q = 0; q < out * B; ++q) uj[q] = vj[q] * m[q];
      }
    }
  }
};

void check_inputs(const std::vector<torch::Tensor>& params, const torch::Tensor& l) {
  TORCH_CHECK(l.dim() == 2 && l.device().is_cpu() && l.is_contiguous(),
              "augmented_dynamics: l must be a contiguous [N, D] CPU tensor");
  for (const auto& p : params) {
    TORCH_CHECK(!p.numel() || (p.device().is_cpu() && p.is_contiguous() &&
                               p.scalar_type() == l.scalar_type()),
                "augmented_dynamics: parameters must be contiguous CPU tensors of the state's dtype");
  }
}

// out [N, D + 1 + R]
torch::Tensor forward(double t, torch::Tensor l, torch::Tensor noise, bool kinetic, bool jacobian,
                      int64_t kind, double beta, double threshold, double alpha,
                      std::vector<torch::Tensor> params) {
  check_inputs(params, l);
  const bool exact = noise.numel() == 0;
  const int64_t n_points = l.size(0), dim = l.size(1);
  const int64_t columns = dim + 1 + int64_t(kinetic) + int64_t(jacobian);
  auto out = torch::empty({n_points, columns}, l.options());
  AT_DISPATCH_FLOATING_TYPES(l.scalar_type(), "augmented_dynamics_forward", [&] {
    using T = scalar_t;
    constexpr int64_t B = kBlock;
    const Net<T> net(params, n_points, dim, exact, ActivationSpec{kind, beta, threshold, alpha});
    std::vector<T> workspace(net.workspace);
    const T* lp = l.data_ptr<T>();
    const T* np = exact ? nullptr : noise.data_ptr<T>();
    T* op = out.data_ptr<T>();
    const T tt = T(t);
    for (int64_t blk = 0; blk * B < n_points; ++blk) {
      const int64_t n0 = blk * B, count = std::min(B, n_points - n0);
      T* ws = workspace.data();
      net.forward(n0, count, tt, lp, np, ws);
      const T* g = ws + net.layers.back().y;  // [D][B]
      const T* u = ws + net.u_out;            // [tangents][D][B]
      for (int64_t p = 0; p < count; ++p) {
        T* row = op + (n0 + p) * columns;
        T tr = T(0);
        for (int64_t i = 0; i < dim; ++i) {
          row[i] = g[i * B + p];
          tr += exact ? u[(i * dim + i) * B + p] : u[i * B + p] * np[(n0 + p) * dim + i];
        }
        row[dim] = -tr;
        int64_t col = dim + 1;
        if (kinetic) {
          T sq = T(0);
          for (int64_t i = 0; i < dim; ++i) sq += g[i * B + p] * g[i * B + p];
          row[col++] = sq;
        }
        if (jacobian) {
          T sq = T(0);
          for (int64_t j = 0; j < net.tangents * dim; ++j) sq += u[j * B + p] * u[j * B + p];
          row[col] = sq;
        }
      }
    }
  });
  return out;
}

// [grad_l, then per layer: w_t, bias, gate_c, gate_t, shift_c (empty if none), shift_t]
std::vector<torch::Tensor> backward(double t, torch::Tensor l, torch::Tensor noise, bool kinetic,
                                    bool jacobian, int64_t kind, double beta, double threshold,
                                    double alpha, std::vector<torch::Tensor> params,
                                    torch::Tensor grad_out) {
  check_inputs(params, l);
  grad_out = grad_out.contiguous();
  const bool exact = noise.numel() == 0;
  const int64_t n_points = l.size(0), dim = l.size(1);
  const int64_t columns = dim + 1 + int64_t(kinetic) + int64_t(jacobian);
  TORCH_CHECK(grad_out.size(0) == n_points && grad_out.size(1) == columns,
              "augmented_dynamics: the output gradient has the wrong shape");
  std::vector<torch::Tensor> grads;
  // every entry is assigned below (the weights' after the last block)
  grads.push_back(torch::empty_like(l));
  for (size_t k = 0; k < params.size(); ++k) {
    grads.push_back(params[k].numel() ? torch::empty_like(params[k]) : torch::Tensor());
  }
  AT_DISPATCH_FLOATING_TYPES(l.scalar_type(), "augmented_dynamics_backward", [&] {
    using T = scalar_t;
    constexpr int64_t B = kBlock;
    const Net<T> net(params, n_points, dim, exact, ActivationSpec{kind, beta, threshold, alpha});
    const int64_t tan = net.tangents, width = net.max_width;
    std::vector<T> workspace(net.workspace);
    // adjoints, [features][B] (grad_u [tangents][features][B])
    std::vector<T> grad_u(tan * width * B), grad_u_prev(tan * width * B), grad_v(tan * width * B);
    std::vector<T> grad_h(width * B), grad_h_prev(width * B), grad_m(width * B),
        grad_a(width * B), grad_p(width * B), grad_z(width * B);
    const T* lp = l.data_ptr<T>();
    const T* np = exact ? nullptr : noise.data_ptr<T>();
    const T* gop = grad_out.data_ptr<T>();
    T* glp = grads[0].data_ptr<T>();
    const T tt = T(t);
    const int64_t last = int64_t(net.layers.size()) - 1;
    // the parameters' gradients per lane, summed over the lanes after the last block: per layer
    // W [in][out][B], then bias, the gate's and the shift's time slopes [out][B] each
    std::vector<std::vector<T>> lanes_w, lanes_b, lanes_p, lanes_z;
    for (const auto& L : net.layers) {
      lanes_w.emplace_back(L.in * L.out * B, T(0));
      lanes_b.emplace_back(L.out * B, T(0));
      lanes_p.emplace_back(L.out * B, T(0));
      lanes_z.emplace_back(L.out * B, T(0));
    }
    for (int64_t blk = 0; blk * B < n_points; ++blk) {
      const int64_t n0 = blk * B, count = std::min(B, n_points - n0);
      T* ws = workspace.data();
      net.forward(n0, count, tt, lp, np, ws);  // the block's intermediates, recomputed
      const T* g = ws + net.layers.back().y;
      const T* u = ws + net.u_out;
      // the output's adjoint; the padding lanes get zero, so they add nothing below
      auto gcol = [&](int64_t p, int64_t c) -> T {
        return p < count ? gop[(n0 + p) * columns + c] : T(0);
      };
      for (int64_t i = 0; i < dim; ++i)
        for (int64_t p = 0; p < B; ++p) grad_h[i * B + p] = gcol(p, i);
      int64_t col = dim + 1;
      if (kinetic) {
        for (int64_t p = 0; p < B; ++p) {
          const T c = T(2) * gcol(p, col);
          for (int64_t i = 0; i < dim; ++i) grad_h[i * B + p] += c * g[i * B + p];
        }
        ++col;
      }
      std::fill(grad_u.begin(), grad_u.begin() + tan * dim * B, T(0));
      for (int64_t p = 0; p < B; ++p) {
        const T grad_tr = -gcol(p, dim);
        for (int64_t i = 0; i < dim; ++i) {
          if (exact) {
            grad_u[(i * dim + i) * B + p] = grad_tr;
          } else {
            grad_u[i * B + p] = p < count ? grad_tr * np[(n0 + p) * dim + i] : T(0);
          }
        }
        if (jacobian) {
          const T c = T(2) * gcol(p, col);
          for (int64_t j = 0; j < tan * dim; ++j) grad_u[j * B + p] += c * u[j * B + p];
        }
      }
      for (int64_t k = last; k >= 0; --k) {
        const Layer<T>& L = net.layers[k];
        const int64_t in = L.in, out = L.out, n_out = out * B;
        const bool identity_tangents = k == 0 && exact;
        const T *h = ws + L.h, *a = ws + L.a, *gate = ws + L.gate, *z = ws + L.z, *y = ws + L.y,
                *d = ws + L.d, *sa = ws + L.s, *m = ws + L.m, *u_in = ws + L.u, *v = ws + L.v;
        T* lw = lanes_w[k].data();
        T* ggc = grads[3 + 6 * k].data_ptr<T>();
        T* gsc = L.shift_c ? grads[5 + 6 * k].data_ptr<T>() : nullptr;
        // u_out = v * m
        std::fill(grad_m.begin(), grad_m.begin() + n_out, T(0));
        for (int64_t j = 0; j < tan; ++j) {
          const T* gu = grad_u.data() + j * n_out;
          const T* vj = v + j * n_out;
          T* gv = grad_v.data() + j * n_out;
          for (int64_t q = 0; q < n_out; ++q) {
            gv[q] = gu[q] * m[q];
            grad_m[q] += gu[q] * vj[q];
          }
        }
        // v = u_in W^T (W^T itself for identity tangents)
        if (identity_tangents) {
          accumulate(grad_v.data(), tan * n_out, lw);  // tan = in here: lanes [in][out][B]
        } else {
          for (int64_t j = 0; j < tan; ++j) {
            outer_accumulate(u_in + j * in * B, grad_v.data() + j * n_out, in, out, lw);
            matvec_block(grad_v.data() + j * n_out, L.w, int64_t(1), out, out, in,
                         static_cast<const T*>(nullptr), grad_u_prev.data() + j * in * B);
          }
        }
        // m = gate sigma'(z) (hidden) or gate (last); y = sigma(z) or z; z = a gate + shift
        if (k < last && net.activation.kind == kSilu) {
          silu_adjoint_block(grad_h.data(), grad_m.data(), a, gate, z, y, d, sa, grad_a.data(),
                             grad_p.data(), grad_z.data(), n_out);
        } else {
          for (int64_t q = 0; q < n_out; ++q) {
            T gs, gz;
            if (k < last) {
              gs = grad_m[q] * d[q];
              gz = grad_h[q] * d[q] + grad_m[q] * gate[q] *
                   second_derivative(net.activation, z[q], y[q], d[q]);
            } else {
              gs = grad_m[q];
              gz = grad_h[q];
            }
            grad_a[q] = gz * gate[q];
            gs += gz * a[q];
            grad_p[q] = gs * (gate[q] - gate[q] * gate[q]);
            grad_z[q] = gz;
          }
        }
        accumulate(grad_a.data(), n_out, lanes_b[k].data());
        accumulate(grad_p.data(), n_out, lanes_p[k].data());
        accumulate(grad_z.data(), n_out, lanes_z[k].data());
        for (int64_t o = 0; o < out; ++o) {
          if (!L.gate_c_shared) {
            for (int64_t p = 0; p < count; ++p) ggc[(n0 + p) * out + o] = grad_p[o * B + p];
          }
          if (gsc) {
            for (int64_t p = 0; p < count; ++p) gsc[(n0 + p) * out + o] = grad_z[o * B + p];
          }
        }
        outer_accumulate(h, grad_a.data(), in, out, lw);
        matvec_block(grad_a.data(), L.w, int64_t(1), out, out, in, static_cast<const T*>(nullptr),
                     grad_h_prev.data());
        std::swap(grad_h, grad_h_prev);
        if (!identity_tangents) std::swap(grad_u, grad_u_prev);
      }
      for (int64_t p = 0; p < count; ++p)
        for (int64_t i = 0; i < dim; ++i) glp[(n0 + p) * dim + i] = grad_h[i * B + p];
    }
    auto lane_sum = [](const T* lanes) {
      T sum = T(0);
      for (int64_t p = 0; p < B; ++p) sum += lanes[p];
      return sum;
    };
    for (int64_t k = 0; k <= last; ++k) {
      const Layer<T>& L = net.layers[k];
      T* gw = grads[1 + 6 * k].data_ptr<T>();
      T* gb = grads[2 + 6 * k].data_ptr<T>();
      T* ggc = grads[3 + 6 * k].data_ptr<T>();
      T* ggt = grads[4 + 6 * k].data_ptr<T>();
      T* gst = grads[6 + 6 * k].data_ptr<T>();
      for (int64_t q = 0; q < L.in * L.out; ++q) gw[q] = lane_sum(lanes_w[k].data() + q * B);
      for (int64_t o = 0; o < L.out; ++o) {
        const T sp = lane_sum(lanes_p[k].data() + o * B);
        gb[o] = lane_sum(lanes_b[k].data() + o * B);
        ggt[o] = sp * tt;
        gst[o] = lane_sum(lanes_z[k].data() + o * B) * tt;
        if (L.gate_c_shared) ggc[o] = sp;
      }
    }
  });
  return grads;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "the augmented CNF dynamics [N, D + 1 + R]");
  m.def("backward", &backward, "their gradients: [l, then 6 per layer]");
}
