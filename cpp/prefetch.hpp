// Cache prefetch hints: no effect on results, only on when memory is fetched.
#pragma once

#if defined(__GNUC__) || defined(__clang__)
#define PE_DDPG_PREFETCH(address) __builtin_prefetch((address), 0)
#define PE_DDPG_PREFETCH_WRITE(address) __builtin_prefetch((address), 1)
#else
#define PE_DDPG_PREFETCH(address) ((void)(address))
#define PE_DDPG_PREFETCH_WRITE(address) ((void)(address))
#endif
