// Entry point that onnxruntime calls when the library is loaded with
// SessionOptions.register_custom_ops_library(path) / RegisterCustomOpsLibrary.
// It only registers: one domain, "sparse4d", holding the ops of this library.
#include "sparse4d_ops.h"

#include <mutex>
#include <vector>

namespace {

// Domains must outlive the sessions created from the options they were added to, so
// they are kept here and released when the library is unloaded.
class DomainKeeper {
 public:
  void Keep(const OrtApi* api, OrtCustomOpDomain* domain) {
    std::lock_guard<std::mutex> lock(mutex_);
    api_ = api;
    domains_.push_back(domain);
  }
  ~DomainKeeper() {
    for (OrtCustomOpDomain* domain : domains_) api_->ReleaseCustomOpDomain(domain);
  }

 private:
  std::mutex mutex_;
  const OrtApi* api_ = nullptr;
  std::vector<OrtCustomOpDomain*> domains_;
};

DomainKeeper& Keeper() {
  static DomainKeeper keeper;
  return keeper;
}

}  // namespace

extern "C" SPARSE4D_EXPORT OrtStatus* ORT_API_CALL RegisterCustomOps(OrtSessionOptions* options,
                                                                 const OrtApiBase* api_base) {
  const OrtApi* api = api_base->GetApi(sparse4d::kOrtApiVersion);
  if (api == nullptr) {
    // OrtApi grows by appending, so version 1 (whose first entry is CreateStatus) is
    // always there to report the mismatch.
    const OrtApi* v1 = api_base->GetApi(1);
    return v1 == nullptr ? nullptr
                         : v1->CreateStatus(ORT_FAIL,
                                            "sparse4d custom ops need onnxruntime >= 1.21 (C API version 21)");
  }

  OrtCustomOpDomain* domain = nullptr;
  if (OrtStatus* status = api->CreateCustomOpDomain(sparse4d::kDomain, &domain)) return status;
  Keeper().Keep(api, domain);

  if (OrtStatus* status = api->CustomOpDomain_Add(domain, sparse4d::DeformableAggregationOp(api))) return status;
  return api->AddCustomOpDomain(options, domain);
}
