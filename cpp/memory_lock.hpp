// Locking the process's memory in RAM, for a real-time control loop: a page that the loop touches must not have to
// come back from swap, nor be faulted in on its first use, inside a period. No Python here.
#pragma once

#include <cerrno>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace pe_ddpg {

// Locks every page mapped now and every page mapped from now on (MCL_FUTURE: a later mapping is faulted in when
// it is made, not when the loop first writes to it). Returns 0, or the errno that refused it: EPERM or ENOMEM
// without the privilege or the RLIMIT_MEMLOCK for it, ENOSYS where the system has no mlockall.
inline int lock_memory() {
#if defined(__linux__)
  return mlockall(MCL_CURRENT | MCL_FUTURE) == 0 ? 0 : errno;
#else
  return ENOSYS;
#endif
}

// Undoes lock_memory: every page of the process may be paged out again. Returns 0, or the errno.
inline int unlock_memory() {
#if defined(__linux__)
  return munlockall() == 0 ? 0 : errno;
#else
  return ENOSYS;
#endif
}

}  // namespace pe_ddpg
