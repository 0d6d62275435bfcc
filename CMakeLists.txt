cmake_minimum_required(VERSION 3.18)
project(cir_native LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)

# pybind11 and Eigen (cmeel-eigen) come from the Python build environment:
# ask that interpreter where they live, so no system package or download is needed.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import os, sys, pybind11; print(pybind11.get_cmake_dir()); print(';'.join(os.path.join(p, 'cmeel.prefix') for p in sys.path if os.path.isdir(os.path.join(p, 'cmeel.prefix'))))"
  OUTPUT_VARIABLE _cir_py_paths OUTPUT_STRIP_TRAILING_WHITESPACE
  RESULT_VARIABLE _cir_py_rc)
if(NOT _cir_py_rc EQUAL 0)
  message(FATAL_ERROR "cir: could not import pybind11 from ${Python_EXECUTABLE}")
endif()
string(REPLACE "\n" ";" _cir_py_paths "${_cir_py_paths}")
list(GET _cir_py_paths 0 pybind11_DIR)
list(REMOVE_AT _cir_py_paths 0)
find_package(pybind11 CONFIG REQUIRED)
find_package(Eigen3 3.4 CONFIG REQUIRED HINTS ${_cir_py_paths})
message(STATUS "cir: Eigen ${Eigen3_VERSION} from ${Eigen3_DIR}")

find_package(OpenMP REQUIRED COMPONENTS CXX)

pybind11_add_module(_native MODULE
  cpp/module.cpp
  cpp/buffer.cpp
  cpp/corr.cpp
  cpp/sampler.cpp
  cpp/bdpnp.cpp)
target_include_directories(_native PRIVATE cpp)
target_link_libraries(_native PRIVATE Eigen3::Eigen OpenMP::OpenMP_CXX)
# Portable optimisation: no -march=native, so a built wheel runs on any x86-64.
# No kernel inspects floating-point exceptions; -fno-trapping-math lets GCC
# vectorise float-to-int conversions and branch-free selects (the sampler's taps).
target_compile_options(_native PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-O3 -fno-math-errno -fno-trapping-math>)
target_compile_definitions(_native PRIVATE EIGEN_NO_DEBUG)

install(TARGETS _native LIBRARY DESTINATION cir)
