// Rng: a fixed sequence per seed on every platform, uniform doubles, unbiased integers, state round trip.
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <vector>

#include "check.hpp"
#include "rng.hpp"

using pe_ddpg::Rng;

// xoshiro256++ seeded through splitmix64, computed independently (in Python
// from the published algorithms). A change here changes every seeded run.
TEST(sequence_is_pinned_for_a_seed) {
  Rng zero(0), answer(42);
  const std::uint64_t expected_zero[] = {0x53175d61490b23dfull, 0x61da6f3dc380d507ull, 0x5c0fdf91ec9a7bfcull,
                                         0x02eebf8c3bbe5e1aull, 0x7eca04ebaf4a5eeaull};
  const std::uint64_t expected_answer[] = {0xd0764d4f4476689full, 0x519e4174576f3791ull, 0xfbe07cfb0c24ed8cull,
                                           0xb37d9f600cd835b8ull, 0xcb231c3874846a73ull};
  for (int i = 0; i < 5; ++i) {
    CHECK_EQ(zero.next(), expected_zero[i]);
    CHECK_EQ(answer.next(), expected_answer[i]);
  }
}

TEST(same_seed_same_numbers_other_seed_other_numbers) {
  Rng a(123), b(123), c(124);
  int same_as_c = 0;
  for (int i = 0; i < 1000; ++i) {
    const std::uint64_t x = a.next();
    CHECK_EQ(x, b.next());
    same_as_c += x == c.next();
  }
  CHECK(same_as_c < 2);
  CHECK_EQ(a.uniform(), b.uniform());
  CHECK_EQ(a.below(1000), b.below(1000));
}

TEST(uniform_is_in_unit_interval_on_a_2_pow_53_grid) {
  Rng rng(7);
  const int n = 400000;
  double sum = 0.0, sum_sq = 0.0;
  int low = 0;
  for (int i = 0; i < n; ++i) {
    const double u = rng.uniform();
    REQUIRE(u >= 0.0 && u < 1.0);
    REQUIRE(std::ldexp(u, 53) == std::floor(std::ldexp(u, 53)));
    sum += u;
    sum_sq += u * u;
    low += u < 0.1;
  }
  // Mean 1/2, variance 1/12, P(u < 0.1) = 0.1: each within about 6 standard errors.
  CHECK(std::fabs(sum / n - 0.5) < 0.003);
  CHECK(std::fabs(sum_sq / n - sum / n * (sum / n) - 1.0 / 12) < 0.002);
  CHECK(std::fabs(static_cast<double>(low) / n - 0.1) < 0.003);
}

TEST(below_stays_in_range_and_is_roughly_uniform) {
  Rng rng(8);
  const std::uint64_t max = std::numeric_limits<std::uint64_t>::max();
  for (std::uint64_t n : {std::uint64_t{1}, std::uint64_t{2}, std::uint64_t{3}, std::uint64_t{7}, std::uint64_t{1000},
                          (std::uint64_t{1} << 32) + 1, (std::uint64_t{1} << 63) + 1, max}) {
    for (int i = 0; i < 20000; ++i) REQUIRE(rng.below(n) < n);
  }
  for (int i = 0; i < 100; ++i) CHECK_EQ(rng.below(1), std::uint64_t{0});

  // Chi-square over 10 buckets; then n = 3 * 2^62, where a biased method is far
  // off: with a plain modulo, values below 2^62 would come half the time, not a third.
  const int draws = 200000;
  std::vector<int> counts(10, 0);
  for (int i = 0; i < draws; ++i) ++counts[rng.below(10)];
  double chi2 = 0.0;
  for (int c : counts) chi2 += (c - draws / 10.0) * (c - draws / 10.0) / (draws / 10.0);
  CHECK(chi2 < 40.0);  // 9 degrees of freedom: P(chi2 > 40) < 1e-5

  // Lemire's multiply-shift without its rejection step would be off another
  // way: it maps 2 of every 4 words to values = 0 mod 3, so those would come half the time.
  const std::uint64_t n = std::uint64_t{3} << 62;
  int low = 0, multiple_of_3 = 0;
  for (int i = 0; i < draws; ++i) {
    const std::uint64_t x = rng.below(n);
    low += x < (std::uint64_t{1} << 62);
    multiple_of_3 += x % 3 == 0;
  }
  CHECK(std::fabs(static_cast<double>(low) / draws - 1.0 / 3) < 0.01);
  CHECK(std::fabs(static_cast<double>(multiple_of_3) / draws - 1.0 / 3) < 0.01);
}

TEST(state_round_trip_continues_the_sequence) {
  Rng a(99);
  for (int i = 0; i < 17; ++i) a.next();
  const Rng::State saved = a.state();
  Rng b(0);
  b.set_state(saved);
  CHECK(b.state() == saved);
  for (int i = 0; i < 100; ++i) CHECK_EQ(a.next(), b.next());
}

TEST(all_zero_state_is_rejected_and_changes_nothing) {
  Rng rng(5);
  const Rng::State before = rng.state();
  CHECK_THROWS(rng.set_state(Rng::State{0, 0, 0, 0}), std::invalid_argument);
  CHECK(rng.state() == before);
  rng.set_state(Rng::State{0, 0, 0, 1});  // any other state is one xoshiro256++ can be in
  CHECK(rng.next() != 0 || rng.next() != 0);
}

PE_DDPG_TEST_MAIN()
