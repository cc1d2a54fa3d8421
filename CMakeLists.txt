cmake_minimum_required(VERSION 3.18...3.31)
project(pe_ddpg LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(PE_DDPG_PYTHON "Build the Python extension pe_ddpg._core" ON)
option(PE_DDPG_TESTS "Build the C++ engine tests (run them with ctest)" OFF)
option(PE_DDPG_SANITIZE "Instrument with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
# CI builds the extension with each compiler it has at -Werror; off by default, so that a newer compiler's new
# warning never stops a user's install.
option(PE_DDPG_WERROR "Fail the extension's build on any compiler warning" OFF)

if(PE_DDPG_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

add_library(pe_ddpg_engine INTERFACE)
target_include_directories(pe_ddpg_engine INTERFACE cpp)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(pe_ddpg_engine INTERFACE -Wall -Wextra -Wpedantic -Wconversion -Wno-sign-conversion)
endif()

if(PE_DDPG_PYTHON)
  find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)
  find_package(pybind11 CONFIG REQUIRED)
  python_add_library(_core MODULE cpp/bindings.cpp WITH_SOABI)
  target_link_libraries(_core PRIVATE pybind11::headers pe_ddpg_engine)
  if(PE_DDPG_WERROR AND CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
    target_compile_options(_core PRIVATE -Werror)
  endif()
  install(TARGETS _core DESTINATION pe_ddpg)
endif()

if(PE_DDPG_TESTS)
  enable_testing()
  add_subdirectory(cpp/tests)
endif()
