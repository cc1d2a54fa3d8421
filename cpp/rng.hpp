// Seedable random numbers that are the same on every platform.
#pragma once

#include <array>
#include <cstdint>
#include <stdexcept>

namespace pe_ddpg {

// Full 64x64 -> 128-bit product, split into high and low words.
inline void multiply_wide(std::uint64_t a, std::uint64_t b, std::uint64_t& hi, std::uint64_t& lo) {
#if defined(__SIZEOF_INT128__)
  __extension__ using uint128 = unsigned __int128;
  const uint128 product = static_cast<uint128>(a) * b;
  hi = static_cast<std::uint64_t>(product >> 64);
  lo = static_cast<std::uint64_t>(product);
#else
  const std::uint64_t a_lo = a & 0xffffffffu, a_hi = a >> 32;
  const std::uint64_t b_lo = b & 0xffffffffu, b_hi = b >> 32;
  const std::uint64_t lo_lo = a_lo * b_lo, hi_lo = a_hi * b_lo, lo_hi = a_lo * b_hi;
  const std::uint64_t middle = (lo_lo >> 32) + (hi_lo & 0xffffffffu) + lo_hi;
  hi = a_hi * b_hi + (hi_lo >> 32) + (middle >> 32);
  lo = (middle << 32) | (lo_lo & 0xffffffffu);
#endif
}

// xoshiro256++ (Blackman and Vigna, "Scrambled linear pseudorandom number
// generators", 2021), seeded through splitmix64 as its authors recommend.
// std::mt19937 would be reproducible, but the standard distributions on top of
// it are implementation-defined, and a seed must give the same batches with
// every compiler and standard library; so the conversions below are ours too.
class Rng {
 public:
  using State = std::array<std::uint64_t, 4>;

  explicit Rng(std::uint64_t seed) {
    for (auto& word : state_) word = splitmix64(seed);
  }

  std::uint64_t next() {
    const std::uint64_t result = rotl(state_[0] + state_[3], 23) + state_[0];
    const std::uint64_t t = state_[1] << 17;
    state_[2] ^= state_[0];
    state_[3] ^= state_[1];
    state_[1] ^= state_[2];
    state_[0] ^= state_[3];
    state_[2] ^= t;
    state_[3] = rotl(state_[3], 45);
    return result;
  }

  // Uniform on [0, 1): the top 53 bits, so every value is an exact multiple of 2^-53.
  double uniform() { return static_cast<double>(next() >> 11) * 0x1.0p-53; }

  // Uniform on {0, ..., n - 1}, n >= 1, without modulo bias (Lemire, "Fast random
  // integer generation in an interval", 2019).
  std::uint64_t below(std::uint64_t n) {
    std::uint64_t hi, lo;
    multiply_wide(next(), n, hi, lo);
    if (lo < n) {
      const std::uint64_t threshold = (0 - n) % n;
      while (lo < threshold) multiply_wide(next(), n, hi, lo);
    }
    return hi;
  }

  const State& state() const { return state_; }

  void set_state(const State& state) {
    if (state[0] == 0 && state[1] == 0 && state[2] == 0 && state[3] == 0)
      throw std::invalid_argument("rng state: all four words are zero, which xoshiro256++ never reaches");
    state_ = state;
  }

 private:
  static std::uint64_t rotl(std::uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

  static std::uint64_t splitmix64(std::uint64_t& x) {
    std::uint64_t z = (x += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    return z ^ (z >> 31);
  }

  State state_{};
};

}  // namespace pe_ddpg
