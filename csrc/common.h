// Shared helpers of the svdjac CPU kernels: argument checks, the batch loop and scratch.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cstdint>
#include <initializer_list>
#include <optional>
#include <string>
#include <vector>

namespace svdjac {

// Checks that `t` is a real floating CPU tensor with at least two dims.
void check_matrix(const at::Tensor& t, const char* op, const char* name);

// Checks that `t` has the given dtype and leading (batch) shape.
void check_like(const at::Tensor& t, const at::Tensor& ref, const char* op,
                const char* name, at::IntArrayRef expected_shape);

// Formats flat batch index `flat` of batch shape `batch` as "(i, j, ...)".
std::string batch_index_string(int64_t flat, at::IntArrayRef batch);

// Runs fn(begin, end) over chunks of [0, batch) with at::parallel_for. Each
// matrix is processed independently of its chunk, so results do not depend
// on the thread count. `work` is the cost of one matrix in flops (roughly).
template <class Fn>
void for_each_chunk(int64_t batch, int64_t work, const Fn& fn) {
  if (batch == 0) return;
  const int64_t target = 1 << 16;  // flops per task worth a thread hand-off
  const int64_t grain = std::max<int64_t>(1, target / std::max<int64_t>(1, work));
  at::parallel_for(0, batch, grain, fn);
}

// The batch dims of `t` (all but its last `core`) followed by `dims`: the shape an output
// with trailing dims `dims` takes for the batch of `t`.
std::vector<int64_t> batch_shape(const at::Tensor& t, int64_t core, std::initializer_list<int64_t> dims);

// Zeroed scratch of n elements that starts on a 64-byte line (std::vector guarantees only 16
// bytes: 64-byte vector loads of rows would then straddle two lines; torch's own allocations
// are 64-byte aligned).
constexpr int64_t kLineBytes = 64;
template <typename T>
class AlignedBuffer {
 public:
  explicit AlignedBuffer(int64_t n) : v_(n + kPad) {
    const auto p = reinterpret_cast<std::uintptr_t>(v_.data());
    data_ = v_.data() + (-p & (kLineBytes - 1)) / sizeof(T);
  }
  T* data() { return data_; }
  T& operator[](size_t i) { return data_[i]; }

 private:
  static constexpr int64_t kPad = kLineBytes / sizeof(T);
  std::vector<T> v_;
  T* data_;
};

// Flattens all leading dims of `t` (which has `core` trailing dims) into one.
at::Tensor flatten_batch(const at::Tensor& t, int64_t core);

}  // namespace svdjac
