// A tiny test harness for the engine's C++ tests: no framework, only the standard library.
//
//   TEST(name) { CHECK(condition); CHECK_EQ(a, b); CHECK_THROWS(expression, std::invalid_argument); }
//   PE_DDPG_TEST_MAIN()
//
// A failed check prints its file, line and expression and the test goes on (a
// failed REQUIRE stops it); the program exits non-zero if any check failed, so
// ctest reports it. `./test_x name` runs only the tests whose name contains "name".
#pragma once

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <exception>
#include <sstream>
#include <string>
#include <vector>

namespace pe_ddpg_test {

struct Case {
  const char* name;
  void (*run)();
};

inline std::vector<Case>& cases() {
  static std::vector<Case> registry;
  return registry;
}

inline long& failures() {
  static long count = 0;
  return count;
}

struct Register {
  Register(const char* name, void (*run)()) { cases().push_back({name, run}); }
};

// Thrown by a failed REQUIRE to end the current test.
struct Abort {};

template <class T>
std::string show(const T& value) {
  std::ostringstream out;
  out.precision(17);
  out << value;
  return out.str();
}

inline void fail(const char* file, int line, const std::string& what) {
  // Only the first few failures of a run are printed: a broken loop must not flood the log.
  if (++failures() <= 50) std::fprintf(stderr, "%s:%d: FAILED: %s\n", file, line, what.c_str());
}

inline int run_all(int argc, char** argv) {
  const char* filter = argc > 1 ? argv[1] : "";
  int ran = 0, failed = 0;
  for (const Case& test : cases()) {
    if (!std::strstr(test.name, filter)) continue;
    const long before = failures();
    const auto start = std::chrono::steady_clock::now();
    try {
      test.run();
    } catch (const Abort&) {
    } catch (const std::exception& error) {
      fail(__FILE__, __LINE__, std::string("unexpected exception: ") + error.what());
    } catch (...) {
      fail(__FILE__, __LINE__, "unexpected exception of unknown type");
    }
    const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    ++ran;
    const bool ok = failures() == before;
    if (!ok) ++failed;
    std::printf("[%s] %s (%.3f s)\n", ok ? "  OK  " : "FAILED", test.name, seconds);
  }
  std::printf("%d passed, %d failed\n", ran - failed, failed);
  return failed == 0 && ran > 0 ? 0 : 1;
}

}  // namespace pe_ddpg_test

#define PE_DDPG_CONCAT_(a, b) a##b
#define PE_DDPG_CONCAT(a, b) PE_DDPG_CONCAT_(a, b)

#define TEST(name)                                                                       \
  static void PE_DDPG_CONCAT(test_, name)();                                             \
  static const ::pe_ddpg_test::Register PE_DDPG_CONCAT(register_, name){#name,           \
                                                                        &PE_DDPG_CONCAT(test_, name)}; \
  static void PE_DDPG_CONCAT(test_, name)()

#define CHECK(condition)                                                                 \
  do {                                                                                   \
    if (!(condition)) ::pe_ddpg_test::fail(__FILE__, __LINE__, "CHECK(" #condition ")"); \
  } while (0)

#define FAIL(message) ::pe_ddpg_test::fail(__FILE__, __LINE__, (message))

#define REQUIRE(condition)                                                                 \
  do {                                                                                     \
    if (!(condition)) {                                                                    \
      ::pe_ddpg_test::fail(__FILE__, __LINE__, "REQUIRE(" #condition ")");                 \
      throw ::pe_ddpg_test::Abort{};                                                       \
    }                                                                                      \
  } while (0)

#define CHECK_EQ(a, b)                                                                             \
  do {                                                                                             \
    const auto check_a_ = (a); /* copies: (a) may refer into a temporary */                        \
    const auto check_b_ = (b);                                                                     \
    if (!(check_a_ == check_b_))                                                                   \
      ::pe_ddpg_test::fail(__FILE__, __LINE__,                                                     \
                           "CHECK_EQ(" #a ", " #b "): " + ::pe_ddpg_test::show(check_a_) + " != " + \
                               ::pe_ddpg_test::show(check_b_));                                    \
  } while (0)

// |a - b| <= tolerance * max(|a|, |b|, tiny): a relative comparison.
#define CHECK_REL(a, b, tolerance)                                                                      \
  do {                                                                                                  \
    const double check_a_ = static_cast<double>(a);                                                     \
    const double check_b_ = static_cast<double>(b);                                                     \
    const double check_scale_ = std::fmax(std::fmax(std::fabs(check_a_), std::fabs(check_b_)), 1e-300); \
    if (!(std::fabs(check_a_ - check_b_) <= (tolerance) * check_scale_))                                \
      ::pe_ddpg_test::fail(__FILE__, __LINE__,                                                          \
                           "CHECK_REL(" #a ", " #b ", " #tolerance "): " + ::pe_ddpg_test::show(check_a_) + \
                               " vs " + ::pe_ddpg_test::show(check_b_));                                \
  } while (0)

// The expression must throw exactly `Type` (or a class derived from it).
#define CHECK_THROWS(expression, Type)                                                                  \
  do {                                                                                                  \
    bool check_threw_ = false;                                                                          \
    try {                                                                                               \
      (void)(expression);                                                                               \
    } catch (const Type&) {                                                                             \
      check_threw_ = true;                                                                              \
    } catch (const std::exception& check_error_) {                                                      \
      ::pe_ddpg_test::fail(__FILE__, __LINE__,                                                          \
                           "CHECK_THROWS(" #expression ", " #Type "): threw another type: " +           \
                               std::string(check_error_.what()));                                       \
      check_threw_ = true;                                                                              \
    }                                                                                                   \
    if (!check_threw_)                                                                                  \
      ::pe_ddpg_test::fail(__FILE__, __LINE__, "CHECK_THROWS(" #expression ", " #Type "): did not throw"); \
  } while (0)

#define PE_DDPG_TEST_MAIN() \
  int main(int argc, char** argv) { return ::pe_ddpg_test::run_all(argc, argv); }
