# The native library of jsph (jsph/native/): the C++ pair loops, contact sweeps, Johnson–Cook
# update and reference rebuild, built at install time by scikit-build-core (pyproject.toml) with
# jaxlib's XLA FFI headers, the pattern of JAX's own FFI example. One build serves every x86-64
# CPU: no -march, the packed loops' AVX2 and AVX-512 variants are chosen at run time
# (native_simd.h). The flags are jsph/native/library.py's FLAGS, so the developer build at run time
# (JSPH_NATIVE_BUILD=runtime) compiles the same code.
cmake_minimum_required(VERSION 3.18)
project(jsph_native LANGUAGES NONE)

set(JSPH_DIR "${CMAKE_CURRENT_SOURCE_DIR}/jsph/native")
set(JSPH_INFO "${CMAKE_CURRENT_BINARY_DIR}/_native_build.py")

# The source hash: SHA-256 of the per-file SHA-256 hex digests, one per line, of the native
# sources in file-name order (jsph/native/library.py: source_hash() computes the same).
file(GLOB JSPH_HASHED RELATIVE "${JSPH_DIR}" "${JSPH_DIR}/native_*.cc" "${JSPH_DIR}/native_*.h")
list(SORT JSPH_HASHED)
set(JSPH_HASH_INPUT "")
foreach(f IN LISTS JSPH_HASHED)
  file(SHA256 "${JSPH_DIR}/${f}" h)
  string(APPEND JSPH_HASH_INPUT "${h}\n")
endforeach()
string(SHA256 JSPH_SOURCE_HASH "${JSPH_HASH_INPUT}")

include(CheckLanguage)
check_language(CXX)
if(NOT CMAKE_CXX_COMPILER)
  # Install without the native library: jsph runs on the pure-JAX loops and says why, once.
  message(WARNING "jsph: no C++ compiler found; installing without the native library "
                  "(the pure-JAX loops run instead)")
  set(JSPH_LIBRARY "None")
  set(JSPH_REASON "no C++ compiler was found when jsph was installed")
  set(JSPH_COMPILER "")
else()
  enable_language(CXX)
  find_package(Python COMPONENTS Interpreter REQUIRED)
  execute_process(
    COMMAND "${Python_EXECUTABLE}" -c
      "import importlib.util, os; print(os.path.join(importlib.util.find_spec('jaxlib').submodule_search_locations[0], 'include'))"
    OUTPUT_VARIABLE XLA_FFI_INCLUDE OUTPUT_STRIP_TRAILING_WHITESPACE
    RESULT_VARIABLE found_jaxlib)
  if(NOT found_jaxlib EQUAL 0 OR NOT EXISTS "${XLA_FFI_INCLUDE}/xla/ffi/api/ffi.h")
    message(FATAL_ERROR "jsph: jaxlib's XLA FFI headers not found (looked in '${XLA_FFI_INCLUDE}')")
  endif()
  execute_process(
    COMMAND "${Python_EXECUTABLE}" -c "import jaxlib.version as v; print(v.__version__)"
    OUTPUT_VARIABLE JSPH_JAXLIB OUTPUT_STRIP_TRAILING_WHITESPACE)

  add_library(jsph_native SHARED
    "${JSPH_DIR}/native_pairs.cc" "${JSPH_DIR}/native_adjoint.cc"
    "${JSPH_DIR}/native_material.cc" "${JSPH_DIR}/native_reference.cc")
  set_target_properties(jsph_native PROPERTIES OUTPUT_NAME jsph_native PREFIX "lib" SUFFIX ".so")
  target_include_directories(jsph_native PRIVATE "${XLA_FFI_INCLUDE}")
  # The flags of jsph/native/library.py's FLAGS, nothing from the build type (-DNDEBUG, -O2, -g).
  set(CMAKE_CXX_FLAGS_RELEASE "")
  set(CMAKE_CXX_FLAGS_DEBUG "")
  set(CMAKE_CXX_FLAGS_RELWITHDEBINFO "")
  target_compile_options(jsph_native PRIVATE -O3 -fno-math-errno -std=c++17)
  target_compile_definitions(jsph_native PRIVATE "JSPH_SOURCE_HASH=\"${JSPH_SOURCE_HASH}\"")
  install(TARGETS jsph_native LIBRARY DESTINATION jsph/native)
  set(JSPH_LIBRARY "\"libjsph_native.so\"")
  set(JSPH_REASON "")
  set(JSPH_COMPILER "${CMAKE_CXX_COMPILER_ID} ${CMAKE_CXX_COMPILER_VERSION}")
endif()

file(WRITE "${JSPH_INFO}"
"\"\"\"The native library this install of jsph built (written by CMakeLists.txt).\"\"\"
LIBRARY = ${JSPH_LIBRARY}
REASON = \"${JSPH_REASON}\"
SOURCE_HASH = \"${JSPH_SOURCE_HASH}\"
COMPILER = \"${JSPH_COMPILER}\"
FLAGS = \"-O3 -fno-math-errno -std=c++17\"
JAXLIB = \"${JSPH_JAXLIB}\"
")
install(FILES "${JSPH_INFO}" DESTINATION jsph/native)
