cmake_minimum_required(VERSION 3.20)
project(seathru VERSION 0.1.0 LANGUAGES C CXX)

# C11 for the core, C++17 only in the adapters that wrap C++-only libraries.
set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS ON)          # gnu11: needed for __attribute__((target)) dispatch
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(SEATHRU_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(SEATHRU_FUZZ "Build libFuzzer targets (needs clang)" OFF)
option(SEATHRU_WERROR "Treat warnings as errors" OFF)

add_compile_options(-Wall -Wextra)
if(SEATHRU_WERROR)
  add_compile_options(-Werror)
endif()
# No -march=native: the binary must run on any x86-64; hot kernels dispatch
# AVX2/AVX-512 at run time (core/st_cpu.h).
if(CMAKE_BUILD_TYPE STREQUAL "Release")
  add_compile_options(-O3)
endif()
if(SEATHRU_FUZZ)
  # Coverage instrumentation in every library, so the fuzzers are guided
  # through the parsers they call; the libFuzzer main is linked into the
  # fuzz targets only.
  add_compile_options(-fsanitize=fuzzer-no-link)
endif()
if(SEATHRU_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer -g)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(OpenMP REQUIRED)
find_package(Threads REQUIRED)
find_package(PkgConfig REQUIRED)
find_package(OpenCV REQUIRED COMPONENTS core imgproc calib3d)
find_package(Ceres REQUIRED)
find_package(Eigen3 REQUIRED)
pkg_check_modules(OIIO REQUIRED IMPORTED_TARGET OpenImageIO)
find_library(OPENMESH_CORE OpenMeshCore REQUIRED)
find_library(OPENMESH_TOOLS OpenMeshTools REQUIRED)
find_library(MATH_LIB m)

include_directories(${CMAKE_SOURCE_DIR})

# One static library per directory; sources are globbed so that adding a module
# needs no edit here.  CONFIGURE_DEPENDS re-globs on each build.
function(st_library name dir)
  file(GLOB srcs CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/${dir}/*.c ${CMAKE_SOURCE_DIR}/${dir}/*.cpp)
  if(NOT srcs)
    # A module directory with no sources yet still links as a dependency.
    set(srcs ${CMAKE_BINARY_DIR}/generated/empty_${name}.c)
    file(WRITE ${srcs} "typedef int st_empty_${name};\n")
  endif()
  add_library(${name} STATIC ${srcs})
  target_link_libraries(${name} PUBLIC OpenMP::OpenMP_C Threads::Threads ${MATH_LIB})
endfunction()

st_library(st_core core)
st_library(st_colmap colmap_ext)
target_link_libraries(st_colmap PUBLIC st_core PkgConfig::OIIO ${OpenCV_LIBS})
target_include_directories(st_colmap PUBLIC ${OpenCV_INCLUDE_DIRS})
# Ceres (pose refinement adapter) is linked where its adapter lives.
target_link_libraries(st_colmap PUBLIC Ceres::ceres Eigen3::Eigen)
st_library(st_field field)
target_link_libraries(st_field PUBLIC st_colmap st_core)
st_library(st_mesh mesh)
target_link_libraries(st_mesh PUBLIC st_field st_colmap st_core ${OPENMESH_TOOLS} ${OPENMESH_CORE})
st_library(st_sim sim)
target_link_libraries(st_sim PUBLIC st_mesh st_colmap st_core)

set(ST_ALL_LIBS st_sim st_mesh st_field st_colmap st_core)

# The command line: every colmap_ext/cli/cmd_NAME.c defines
#   int st_cmd_NAME(int argc, char **argv);
# and a short help string st_cmd_NAME_help.  The table is generated.
file(GLOB cmd_srcs CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/colmap_ext/cli/cmd_*.c)
set(cmd_decls "")
set(cmd_rows "")
foreach(src ${cmd_srcs})
  get_filename_component(stem ${src} NAME_WE)
  string(REGEX REPLACE "^cmd_" "" cname ${stem})
  string(APPEND cmd_decls "int st_cmd_${cname}(int argc, char **argv);\nextern const char st_cmd_${cname}_help[];\n")
  string(APPEND cmd_rows "  {\"${cname}\", st_cmd_${cname}, st_cmd_${cname}_help},\n")
endforeach()
configure_file(${CMAKE_SOURCE_DIR}/colmap_ext/cli/commands.h.in ${CMAKE_BINARY_DIR}/generated/st_commands.h @ONLY)
file(GLOB cli_common CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/colmap_ext/cli/cli_*.c)
add_executable(seathru ${CMAKE_SOURCE_DIR}/colmap_ext/cli/main.c ${cmd_srcs} ${cli_common})
target_include_directories(seathru PRIVATE ${CMAKE_BINARY_DIR}/generated)
target_link_libraries(seathru PRIVATE ${ST_ALL_LIBS})
set_target_properties(seathru PROPERTIES LINKER_LANGUAGE CXX)

# Tests: every tests/test_NAME.c is one ctest test.  They find the CLI and the
# colmap binary through environment variables set here.
enable_testing()
file(GLOB test_srcs CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/tests/test_*.c)
foreach(src ${test_srcs})
  get_filename_component(tname ${src} NAME_WE)
  add_executable(${tname} ${src} ${CMAKE_SOURCE_DIR}/tests/st_test.c)
  target_link_libraries(${tname} PRIVATE ${ST_ALL_LIBS})
  set_target_properties(${tname} PROPERTIES LINKER_LANGUAGE CXX)
  add_test(NAME ${tname} COMMAND ${tname})
  # OMP_WAIT_POLICY=passive: ctest -j runs several tests, each with a thread
  # per core; OpenMP's default spin at every barrier then takes the cores from
  # the other test (two pose-refining trainings side by side on 2 cores: 3.8-5.8 s
  # against 2.6 s passive).  One process alone, as users run it, keeps the spin.
  set_tests_properties(${tname} PROPERTIES
    ENVIRONMENT "SEATHRU_BIN=$<TARGET_FILE:seathru>;SEATHRU_TEST_TMP=${CMAKE_BINARY_DIR}/test_tmp;SEATHRU_SOURCE_DIR=${CMAKE_SOURCE_DIR};QT_QPA_PLATFORM=offscreen;OMP_WAIT_POLICY=passive"
    TIMEOUT 900)
endforeach()

# Benchmark programs: tests/bench/bench_NAME.c, built beside the tests but not
# run by ctest (speed lives in benchmarks, scripts/bench_*).
file(GLOB bench_srcs CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/tests/bench/bench_*.c)
foreach(src ${bench_srcs})
  get_filename_component(bname ${src} NAME_WE)
  add_executable(${bname} ${src})
  target_link_libraries(${bname} PRIVATE ${ST_ALL_LIBS})
  set_target_properties(${bname} PROPERTIES LINKER_LANGUAGE CXX)
endforeach()

# Fuzz targets: tests/fuzz/fuzz_NAME.c defines LLVMFuzzerTestOneInput; each runs
# for a bounded time in ctest when SEATHRU_FUZZ is on.
if(SEATHRU_FUZZ)
  file(GLOB fuzz_srcs CONFIGURE_DEPENDS ${CMAKE_SOURCE_DIR}/tests/fuzz/fuzz_*.c)
  foreach(src ${fuzz_srcs})
    get_filename_component(fname ${src} NAME_WE)
    add_executable(${fname} ${src})
    target_compile_options(${fname} PRIVATE -fsanitize=fuzzer)
    target_link_options(${fname} PRIVATE -fsanitize=fuzzer)
    target_link_libraries(${fname} PRIVATE ${ST_ALL_LIBS})
    set_target_properties(${fname} PROPERTIES LINKER_LANGUAGE CXX)
    add_test(NAME ${fname} COMMAND ${fname} -max_total_time=20 -rss_limit_mb=2048 -timeout=10)
    set_tests_properties(${fname} PROPERTIES TIMEOUT 120)
  endforeach()
endif()
