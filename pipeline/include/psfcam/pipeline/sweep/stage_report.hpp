#pragma once
// The sweep's stages report like every other mode's (psfcam/pipeline/report.hpp).

#include "psfcam/pipeline/report.hpp"

namespace psfcam::pipeline::sweep {

using pipeline::StageReport;
using pipeline::StageTimer;

}  // namespace psfcam::pipeline::sweep
