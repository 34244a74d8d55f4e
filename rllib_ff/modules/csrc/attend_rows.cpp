// Single-query attention over ragged groups of token hidden layers, forward and backward, for
// rllib_ff.modules.agent (the attention backbone's learner and acting passes; built at first use
// by rllib_ff.modules.native).
//
// Agent-step i owns the c_i = start[i + 1] - start[i] packed rows rows[start[i] : start[i + 1]]
// ([P, F]). Its hidden layers are h_j = relu(rows_j @ w) ([F, K] -> K wide), and per head
// h = 0..H-1, with the folded query u[h, i] (K wide):
//   scores_hj = u[h, i] . h_j,   a_hj = softmax_j(scores_hj),   context[h, i] = sum_j a_hj h_j.
// forward  -> context [H, M, K], weights a [P, H].
// backward (d_context [H, M, K]) -> d_u [H, M, K], d_w [F, K], and d_rows [P, F] when asked.
// start must be non-decreasing within [0, P]; the buffers are sized by the most rows of one
// agent-step, taken from start itself.
//
// Why a kernel: per agent-step these are products of a few rows (c ~ 5) by K = 128, which batched
// GEMM libraries run at a few GFLOP/s; here each agent-step's hidden layers are made in an
// L1-resident buffer, used for the scores, the softmax and the context at once, and dropped (the
// backward makes them again), so no row-sized or hidden-wide tensor is ever written to memory.
// Vectors are GCC/Clang vector extensions of 64 bytes (one AVX-512 register, two AVX2 ones);
// K must be a multiple of 64 / sizeof(scalar) with K / that in {1, 2, 4, 8, 16} (the Python side
// checks this and uses its pure-torch path otherwise).
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

template <typename T> struct VecOf;
template <> struct VecOf<float> { typedef float type __attribute__((vector_size(64), aligned(4))); };
template <> struct VecOf<double> { typedef double type __attribute__((vector_size(64), aligned(8))); };

constexpr int64_t kGrain = 64;  // agent-steps per parallel_for task (one task when torch has 1 thread)

template <typename T, int NV>
struct Attend {
  using V = typename VecOf<T>::type;
  static constexpr int L = 64 / sizeof(T);
  static constexpr int K = NV * L;

  static inline T hsum(V x) {
    T s = 0;
    for (int l = 0; l < L; ++l) s += x[l];
    return s;
  }

  static inline const V* vec(const T* p) { return reinterpret_cast<const V*>(p); }
  static inline V* vec(T* p) { return reinterpret_cast<V*>(p); }

  // hid[j] = relu(r_j @ w) for the c rows r (stride F); NV accumulators stay in registers.
  static inline void hidden(const T* r, const T* w, int64_t F, int64_t c, V* hid) {
    const V zero = V{};
    for (int64_t j = 0; j < c; ++j) {
      V acc[NV];
      for (int v = 0; v < NV; ++v) acc[v] = zero;
      const T* rj = r + j * F;
      for (int64_t f = 0; f < F; ++f) {
        const V* wf = vec(w + f * K);
        const T x = rj[f];
        for (int v = 0; v < NV; ++v) acc[v] += x * wf[v];
      }
      for (int v = 0; v < NV; ++v) hid[j * NV + v] = acc[v] > zero ? acc[v] : zero;
    }
  }

  static inline T dot(const V* a, const V* b) {
    V acc = a[0] * b[0];
    for (int v = 1; v < NV; ++v) acc += a[v] * b[v];
    return hsum(acc);
  }

  static void forward(const T* rows, const T* w, const T* u, const int64_t* start, T* ctx, T* wts, int64_t M,
                      int64_t F, int64_t H, int64_t max_c) {
    at::parallel_for(0, M, kGrain, [&](int64_t b, int64_t e) {
      std::vector<V> hid(max_c * NV);
      std::vector<T> s(max_c);
      for (int64_t i = b; i < e; ++i) {
        const int64_t r0 = start[i], c = start[i + 1] - r0;
        hidden(rows + r0 * F, w, F, c, hid.data());
        for (int64_t h = 0; h < H; ++h) {
          const V* uh = vec(u + (h * M + i) * K);
          T mx = -INFINITY;
          for (int64_t j = 0; j < c; ++j) {
            s[j] = dot(uh, &hid[j * NV]);
            mx = s[j] > mx ? s[j] : mx;
          }
          T sum = 0;
          for (int64_t j = 0; j < c; ++j) {
            s[j] = std::exp(s[j] - mx);
            sum += s[j];
          }
          const T inv = c ? T(1) / sum : T(0);
          V out[NV];
          for (int v = 0; v < NV; ++v) out[v] = V{};
          for (int64_t j = 0; j < c; ++j) {
            const T a = s[j] * inv;
            wts[(r0 + j) * H + h] = a;
            for (int v = 0; v < NV; ++v) out[v] += a * hid[j * NV + v];
          }
          V* ch = vec(ctx + (h * M + i) * K);
          for (int v = 0; v < NV; ++v) ch[v] = out[v];
        }
      }
    });
  }

  static void backward(const T* rows, const T* w, const T* u, const int64_t* start, const T* wts, const T* dctx,
                       T* du, T* dw_out, T* drows, int64_t M, int64_t F, int64_t H, int64_t max_c) {
    // One d_w accumulator per task: tasks never share one, and they are summed in task order, so
    // the result does not depend on which thread ran which task.
    const int64_t n_tasks = (M + kGrain - 1) / kGrain;
    std::vector<V> dws(std::max<int64_t>(n_tasks, 1) * F * NV, V{});
    at::parallel_for(0, n_tasks, 1, [&](int64_t t_begin, int64_t t_end) {
      std::vector<V> hid(max_c * NV);
      std::vector<T> ds(H * max_c);
      for (int64_t i = t_begin * kGrain; i < std::min(M, t_end * kGrain); ++i) {
        V* dw = &dws[(i / kGrain) * F * NV];
        const int64_t r0 = start[i], c = start[i + 1] - r0;
        const T* r = rows + r0 * F;
        hidden(r, w, F, c, hid.data());
        for (int64_t h = 0; h < H; ++h) {
          const V* dch = vec(dctx + (h * M + i) * K);
          T* dsh = ds.data() + h * max_c;
          T weighted = 0;  // sum_j a_hj d_a_hj
          for (int64_t j = 0; j < c; ++j) {
            dsh[j] = dot(dch, &hid[j * NV]);  // d_a_hj
            weighted += dsh[j] * wts[(r0 + j) * H + h];
          }
          V out[NV];
          for (int v = 0; v < NV; ++v) out[v] = V{};
          for (int64_t j = 0; j < c; ++j) {
            dsh[j] = wts[(r0 + j) * H + h] * (dsh[j] - weighted);  // softmax backward: d_scores_hj
            for (int v = 0; v < NV; ++v) out[v] += dsh[j] * hid[j * NV + v];
          }
          V* duh = vec(du + (h * M + i) * K);
          for (int v = 0; v < NV; ++v) duh[v] = out[v];
        }
        const V zero = V{};
        for (int64_t j = 0; j < c; ++j) {
          // d_h_j = sum_h a_hj d_context[h] + d_scores_hj u[h], through relu.
          V g[NV];
          for (int v = 0; v < NV; ++v) g[v] = zero;
          for (int64_t h = 0; h < H; ++h) {
            const T a = wts[(r0 + j) * H + h], d = ds[h * max_c + j];
            const V* dch = vec(dctx + (h * M + i) * K);
            const V* uh = vec(u + (h * M + i) * K);
            for (int v = 0; v < NV; ++v) g[v] += a * dch[v] + d * uh[v];
          }
          for (int v = 0; v < NV; ++v) g[v] = hid[j * NV + v] > zero ? g[v] : zero;
          const T* rj = r + j * F;
          for (int64_t f = 0; f < F; ++f) {
            const T x = rj[f];
            V* dwf = dw + f * NV;
            for (int v = 0; v < NV; ++v) dwf[v] += x * g[v];
          }
          if (drows != nullptr) {
            T* dr = drows + (r0 + j) * F;
            for (int64_t f = 0; f < F; ++f) dr[f] = dot(g, vec(w + f * K));
          }
        }
      }
    });
    V* out = vec(dw_out);
    for (int64_t x = 0; x < F * NV; ++x) {
      V acc = V{};
      for (int64_t t = 0; t < n_tasks; ++t) acc += dws[t * F * NV + x];
      out[x] = acc;
    }
  }
};

template <typename T, typename Fn>
void dispatch_width(int64_t K, Fn&& fn) {
  constexpr int64_t L = 64 / sizeof(T);
  TORCH_CHECK(K % L == 0, "attend_rows: K = ", K, " is not a multiple of ", L);
  switch (K / L) {
    case 1: fn(Attend<T, 1>{}); break;
    case 2: fn(Attend<T, 2>{}); break;
    case 4: fn(Attend<T, 4>{}); break;
    case 8: fn(Attend<T, 8>{}); break;
    case 16: fn(Attend<T, 16>{}); break;
    default: TORCH_CHECK(false, "attend_rows: K / ", L, " = ", K / L, " is not one of 1, 2, 4, 8, 16");
  }
}

// Checks the inputs and returns the most rows of one agent-step (the size of the kernels' buffers).
int64_t check_inputs(const torch::Tensor& rows, const torch::Tensor& w, const torch::Tensor& u,
                     const torch::Tensor& start) {
  TORCH_CHECK(rows.dim() == 2 && w.dim() == 2 && u.dim() == 3 && start.dim() == 1, "attend_rows: bad ranks");
  TORCH_CHECK(rows.size(1) == w.size(0) && u.size(2) == w.size(1), "attend_rows: rows, w and u do not fit");
  TORCH_CHECK(start.size(0) == u.size(1) + 1, "attend_rows: start must have M + 1 entries");
  TORCH_CHECK(rows.scalar_type() == u.scalar_type() && w.scalar_type() == u.scalar_type(),
              "attend_rows: rows, w and u must have one dtype");
  TORCH_CHECK(start.scalar_type() == torch::kInt64, "attend_rows: start must be int64");
  TORCH_CHECK(rows.is_contiguous() && w.is_contiguous() && u.is_contiguous() && start.is_contiguous(),
              "attend_rows: inputs must be contiguous");
  TORCH_CHECK(rows.device().is_cpu(), "attend_rows: CPU tensors only");
  const int64_t* s = start.data_ptr<int64_t>();
  const int64_t M = u.size(1);
  TORCH_CHECK(s[0] >= 0 && s[M] <= rows.size(0), "attend_rows: start must index rows (0 <= start <= P)");
  int64_t max_c = 0;
  for (int64_t i = 0; i < M; ++i) {
    TORCH_CHECK(s[i + 1] >= s[i], "attend_rows: start must be non-decreasing");
    max_c = std::max(max_c, s[i + 1] - s[i]);
  }
  return max_c;
}

std::vector<torch::Tensor> attend_forward(const torch::Tensor& rows, const torch::Tensor& w, const torch::Tensor& u,
                                          const torch::Tensor& start) {
  const int64_t max_c = check_inputs(rows, w, u, start);
  const int64_t P = rows.size(0), F = rows.size(1), K = w.size(1), H = u.size(0), M = u.size(1);
  auto ctx = torch::empty({H, M, K}, u.options());
  auto wts = torch::empty({P, H}, u.options());
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "attend_forward", [&] {
    dispatch_width<scalar_t>(K, [&](auto a) {
      decltype(a)::forward(rows.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(), u.data_ptr<scalar_t>(),
                           start.data_ptr<int64_t>(), ctx.data_ptr<scalar_t>(), wts.data_ptr<scalar_t>(), M, F, H,
                           max_c);
    });
  });
  return {ctx, wts};
}

std::vector<torch::Tensor> attend_backward(const torch::Tensor& rows, const torch::Tensor& w, const torch::Tensor& u,
                                           const torch::Tensor& start, const torch::Tensor& wts,
                                           const torch::Tensor& dctx, bool need_rows) {
  const int64_t max_c = check_inputs(rows, w, u, start);
  TORCH_CHECK(dctx.sizes() == u.sizes() && dctx.is_contiguous(), "attend_rows: d_context must be contiguous like u");
  TORCH_CHECK(wts.dim() == 2 && wts.size(0) == rows.size(0) && wts.size(1) == u.size(0) && wts.is_contiguous() &&
                  wts.scalar_type() == u.scalar_type(),
              "attend_rows: weights must be the forward's [P, H]");
  const int64_t F = rows.size(1), K = w.size(1), H = u.size(0), M = u.size(1);
  auto du = torch::empty_like(u);
  auto dw = torch::empty({F, K}, w.options());
  auto drows = need_rows ? torch::empty_like(rows) : torch::Tensor();
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "attend_backward", [&] {
    dispatch_width<scalar_t>(K, [&](auto a) {
      decltype(a)::backward(rows.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(), u.data_ptr<scalar_t>(),
                            start.data_ptr<int64_t>(), wts.data_ptr<scalar_t>(), dctx.data_ptr<scalar_t>(),
                            du.data_ptr<scalar_t>(), dw.data_ptr<scalar_t>(),
                            need_rows ? drows.data_ptr<scalar_t>() : nullptr, M, F, H, max_c);
    });
  });
  return {du, dw, drows};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &attend_forward, "context [H, M, K], weights [P, H]");
  m.def("backward", &attend_backward, "d_u [H, M, K], d_w [F, K], d_rows [P, F] (undefined unless need_rows)");
}
