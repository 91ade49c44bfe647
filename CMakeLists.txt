# The kernel library of sosmc (sosmc.sim.native.prebuilt), built by scikit-build-core: the generated C of the
# shipped scenarios' Monte Carlo loops (src/sosmc/sim/native/prebuilt/*.c, made by
# `python -m sosmc.studies.montecarlo.kernels`),
# each compiled once per instruction set it is written for, into one shared library loaded with ctypes.
# Without a C compiler (or with -Ccmake.define.SOSMC_PREBUILT=OFF) the package installs without it: batched runs
# then compile their loop on first use, or run in JAX.
cmake_minimum_required(VERSION 3.18...3.31)
project(sosmc LANGUAGES NONE)

option(SOSMC_PREBUILT "compile the shipped kernels into the package" ON)
if(NOT SOSMC_PREBUILT)
  message(STATUS "sosmc: SOSMC_PREBUILT is OFF; installing without the compiled kernels")
  return()
endif()
include(CheckLanguage)
check_language(C)
if(NOT CMAKE_C_COMPILER)
  message(WARNING "sosmc: no C compiler found; installing without the compiled kernels (large batched runs "
                  "compile their loop on first use where a compiler is found then, else run in JAX)")
  return()
endif()
enable_language(C)
if(NOT CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
  message(WARNING "sosmc: the kernels need GCC or clang (vector extensions), not ${CMAKE_C_COMPILER_ID}; "
                  "installing without them")
  return()
endif()

set(NATIVE ${CMAKE_CURRENT_SOURCE_DIR}/src/sosmc/sim/native)
file(GLOB SOURCES ${NATIVE}/prebuilt/*.c)
# the same flags as a kernel compiled at run time (sosmc/sim/native/toolchain.py), less -march=native
set(COMMON -O2 -fno-math-errno -fno-trapping-math -ffp-contract=fast -Wno-psabi)
if(CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64|amd64|i.86")
  set(ISAS avx512 avx2 base)
else()
  set(ISAS base)
endif()
# exactly what sosmc_cpu_level() checks (cpu_level.c), nothing more
set(FLAGS_avx512 -mavx512f -mavx512dq -mavx512vl -mavx512bw -mavx2 -mfma -mtune=skylake-avx512)
set(FLAGS_avx2 -mavx2 -mfma -mtune=haswell)
set(FLAGS_base)
set(LANES_avx512 8)
set(LANES_avx2 4)
set(LANES_base 4)

add_library(_kernels SHARED ${NATIVE}/cpu_level.c)
set_target_properties(_kernels PROPERTIES C_STANDARD 11 C_EXTENSIONS ON)
target_compile_options(_kernels PRIVATE ${COMMON})
set(N 0)
foreach(src IN LISTS SOURCES)
  get_filename_component(digest ${src} NAME_WE)
  string(SUBSTRING ${digest} 0 16 short)
  file(STRINGS ${src} lanes_line REGEX "^#define LANES [0-9]+$")
  string(REGEX REPLACE "^#define LANES " "" lanes "${lanes_line}")
  foreach(isa IN LISTS ISAS)
    if(lanes STREQUAL LANES_${isa})
      # one translation unit per (source, instruction set), its entry renamed to sosmc_<digest[:16]>_<isa>
      set(unit ${CMAKE_CURRENT_BINARY_DIR}/units/${short}_${isa}.c)
      file(CONFIGURE OUTPUT ${unit} CONTENT "#define sosmc_kernel sosmc_${short}_${isa}\n#include \"${src}\"\n")
      target_sources(_kernels PRIVATE ${unit})
      set_source_files_properties(${unit} PROPERTIES COMPILE_OPTIONS "${FLAGS_${isa}}" OBJECT_DEPENDS ${src})
      math(EXPR N "${N} + 1")
    endif()
  endforeach()
endforeach()
message(STATUS "sosmc: ${N} compiled kernels (${ISAS})")
target_link_libraries(_kernels PRIVATE m)
install(TARGETS _kernels LIBRARY DESTINATION sosmc/sim/native RUNTIME DESTINATION sosmc/sim/native)
