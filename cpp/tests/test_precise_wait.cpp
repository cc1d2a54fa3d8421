// precise_wait: never returns before its moment, and says how long after it it returned.
#include <chrono>
#include <limits>

#include "check.hpp"
#include "precise_wait.hpp"

using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point start) { return std::chrono::duration<double>(Clock::now() - start).count(); }

TEST(returns_at_the_moment_or_after_and_reports_how_long_after) {
  for (const double spin : {0.0, 0.002, 1.0}) {  // sleep only; sleep then spin; spin only
    const Clock::time_point start = Clock::now();
    const double late = pe_ddpg::precise_wait(0.005, spin);
    const double elapsed = seconds_since(start);
    CHECK(late >= 0.0);
    CHECK(elapsed >= 0.005);
    // The lateness is measured before returning, so it cannot exceed what the caller then measures.
    CHECK(0.005 + late <= elapsed + 1e-6);
  }
}

TEST(a_moment_already_past_returns_at_once_with_how_long_ago_it_was) {
  const Clock::time_point start = Clock::now();
  CHECK_EQ(pe_ddpg::precise_wait(-0.25, 0.001), 0.25);
  CHECK_EQ(pe_ddpg::precise_wait(0.0, 0.0), 0.0);
  CHECK_EQ(pe_ddpg::precise_wait(std::numeric_limits<double>::quiet_NaN(), 0.001), 0.0);
  CHECK(seconds_since(start) < 1.0);  // catches a wait for the absolute value
}

PE_DDPG_TEST_MAIN()
