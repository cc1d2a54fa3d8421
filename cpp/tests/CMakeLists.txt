# The engine's C++ tests: plain executables on the header-only engine, no
# Python and no test framework. Each exits non-zero when a check fails.
#   cmake -S . -B build/cpp-tests -DPE_DDPG_PYTHON=OFF -DPE_DDPG_TESTS=ON
#   cmake --build build/cpp-tests -j2 && ctest --test-dir build/cpp-tests --output-on-failure
find_package(Threads REQUIRED)
option(PE_DDPG_TESTS_WERROR "Fail the test build on any compiler warning" ON)

set(PE_DDPG_TEST_NAMES sum_tree rng memory transition_store sampler order_tree rank_sampler replay_buffer
    precise_wait)
foreach(name IN LISTS PE_DDPG_TEST_NAMES)
  add_executable(test_${name} test_${name}.cpp)
  target_link_libraries(test_${name} PRIVATE pe_ddpg_engine Threads::Threads)
  if(PE_DDPG_TESTS_WERROR AND CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
    # The tests are held to the engine's warnings (-Wall -Wextra -Wpedantic
    # -Wconversion, from pe_ddpg_engine), and any warning fails their build.
    target_compile_options(test_${name} PRIVATE -Werror)
  endif()
  add_test(NAME ${name} COMMAND test_${name})
  # Sanitizer reports must fail the test, never just print.
  set_tests_properties(${name} PROPERTIES TIMEOUT 300
    ENVIRONMENT "ASAN_OPTIONS=abort_on_error=0:halt_on_error=1:detect_leaks=1;UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1")
endforeach()
