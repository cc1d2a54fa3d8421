// A wait precise to microseconds: the operating system's sleep until shortly before the moment, then a busy-wait
// on the steady clock. The OS's sleep alone wakes late (timer slack and scheduler latency: up to milliseconds
// on a busy machine); the busy-wait costs at most `spin` seconds of one core per wait. No Python here: the
// bindings release the GIL around it, so a thread beside the waiting one runs meanwhile.
#pragma once

#include <chrono>
#include <cmath>
#include <thread>

#if defined(__x86_64__) || defined(__i386__) || defined(_M_X64) || defined(_M_IX86)
#include <immintrin.h>
#define PE_DDPG_SPIN_HINT() _mm_pause()
#elif defined(__aarch64__) && (defined(__GNUC__) || defined(__clang__))
#define PE_DDPG_SPIN_HINT() __asm__ __volatile__("yield")
#else
#define PE_DDPG_SPIN_HINT() ((void)0)
#endif

namespace pe_ddpg {

// Returns `seconds` after the call, or just after that; at once for a duration that is not above zero. `spin` is
// how long before the moment the sleep ends and the busy-wait begins (not below zero). The result is how long
// after the moment it returned, in seconds (for a moment already past, how long ago that was): what the OS and,
// on a virtual machine, the hypervisor added to the wait, a sleep that woke past the moment or a busy-wait that
// lost its core.
inline double precise_wait(double seconds, double spin) {
  using Clock = std::chrono::steady_clock;
  using Seconds = std::chrono::duration<double>;
  const Clock::time_point start = Clock::now();
  if (!(seconds > 0.0)) return std::isnan(seconds) ? 0.0 : -seconds;  // a moment already past: at once
  const auto deadline = start + std::chrono::duration_cast<Clock::duration>(Seconds(seconds));
  if (seconds > spin) {
    std::this_thread::sleep_until(deadline - std::chrono::duration_cast<Clock::duration>(Seconds(spin)));
  }
  // The hint tells the core this is a wait: a hyperthread sibling (the learner's, say) keeps more of the core.
  Clock::time_point now = Clock::now();
  while (now < deadline) {
    PE_DDPG_SPIN_HINT();
    now = Clock::now();
  }
  return Seconds(now - deadline).count();
}

}  // namespace pe_ddpg
