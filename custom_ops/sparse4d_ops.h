// Shared declarations of the sparse4d custom-op library.
//
// The library speaks only the onnxruntime C API (onnxruntime_c_api.h) and never links
// libonnxruntime: every call goes through the OrtApi table that onnxruntime hands to
// RegisterCustomOps. It asks for API version 21 (onnxruntime 1.21) and fills its
// OrtCustomOp structs at that version, so it loads in every onnxruntime >= 1.21 even
// when it was compiled against newer headers.
#pragma once

#include <onnxruntime_c_api.h>

#include <cstddef>
#include <cstdint>

// onnxruntime's ORT_EXPORT is empty on Linux; the library is built with hidden
// visibility, so its one entry point is exported explicitly.
#if defined(_WIN32)
#define SPARSE4D_EXPORT __declspec(dllexport)
#else
#define SPARSE4D_EXPORT __attribute__((visibility("default")))
#endif

static_assert(ORT_API_VERSION >= 21, "the onnxruntime headers must be version 1.21 or newer");

namespace sparse4d {

// The OrtApi / OrtCustomOp version this library is written against.
constexpr uint32_t kOrtApiVersion = 21;

// Custom-op domain of every op in this library.
constexpr const char* kDomain = "sparse4d";

// sparse4d::DeformableAggregation (since_version 1); see deformable_aggregation.cc.
// Returns a process-wide op description bound to `api`, which must outlive it.
const OrtCustomOp* DeformableAggregationOp(const OrtApi* api);

}  // namespace sparse4d

// The same op without onnxruntime, for callers that bring their own runtime (OpenVINO's
// custom op in runtime.backends.openvino calls it through ctypes). Input i (0..4, in the
// order above) has ONNX element type types[i] (1 float, 6 int32, 7 int64), rank ranks[i],
// dims dims[i] and dense row-major data data[i]. out must hold out_size = bs * A * C floats.
// The rows are split over num_threads threads (1..1024); the result is bitwise the same for
// every count. Returns 0, or 1 for invalid input and 2 for a failure of the machine (an
// instruction set forced by SPARSE4D_KERNEL_ISA that the CPU lacks, memory), with a
// NUL-terminated message in error[0 .. error_size).
extern "C" SPARSE4D_EXPORT int sparse4d_deformable_aggregation(const int32_t* types, const int64_t* const* dims,
                                                              const int64_t* ranks, const void* const* data,
                                                              float* out, int64_t out_size, int32_t num_threads,
                                                              char* error, size_t error_size);

