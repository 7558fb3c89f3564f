// The declarative parameter table (param_table.hpp) through the sweep's table: one reader, one bool
// rule, errors naming the key, ranges, choices, cross rules, and to_json/parse agreeing.
#include <gtest/gtest.h>

#include <string>

#include "psfcam/pipeline/sweep/sweep_pipeline.hpp"

namespace psfcam::pipeline {
namespace {

using sweep::parse_sweep_params;
using sweep::SweepParams;

std::string error_field(const nlohmann::json& params) {
  try {
    parse_sweep_params(params);
  } catch (const PipelineError& e) {
    return e.field();
  }
  return "(accepted)";
}

TEST(ParamTable, DefaultsRoundTripThroughToJson) {
  const SweepParams defaults;
  const nlohmann::json j = sweep::to_json(defaults);
  EXPECT_EQ(j.size(), sweep::sweep_param_table().params().size());
  EXPECT_EQ(sweep::to_json(parse_sweep_params(j)), j);
  EXPECT_EQ(sweep::to_json(parse_sweep_params(nullptr)), j);
  EXPECT_EQ(j["d"], 7);
  EXPECT_EQ(j["stabilise"], "auto");
}

TEST(ParamTable, NumbersAndBooleansMayComeAsText) {
  const SweepParams p =
      parse_sweep_params({{"d", "9"}, {"tau", "0.5"}, {"edge_keep", "false"}, {"hp_prefilter", true}});
  EXPECT_EQ(p.d, 9);
  EXPECT_DOUBLE_EQ(p.tau, 0.5);
  EXPECT_FALSE(p.edge_keep);
  EXPECT_TRUE(p.hp_prefilter);
  // A string parameter that takes a boolean maps it to its on/off choices.
  EXPECT_EQ(parse_sweep_params({{"aif_prefilter", false}}).aif_prefilter, "off");
}

TEST(ParamTable, EveryRejectionNamesItsKey) {
  EXPECT_EQ(error_field({{"no_such_key", 1}}), "params.no_such_key");
  EXPECT_EQ(error_field({{"d", 4}}), "params.d");                          // odd only
  EXPECT_EQ(error_field({{"d", 7.5}}), "params.d");                        // an integer
  EXPECT_EQ(error_field({{"d", "seven"}}), "params.d");                    // a number
  EXPECT_EQ(error_field({{"tau", 0}}), "params.tau");                      // open lower end
  EXPECT_EQ(error_field({{"min_contrast", 1}}), "params.min_contrast");    // [0, 1)
  EXPECT_EQ(error_field({{"edge_keep", 1}}), "params.edge_keep");          // not a boolean
  EXPECT_EQ(error_field({{"method", "magic"}}), "params.method");          // not a choice
  EXPECT_EQ(error_field({{"seg_downscale", 3}}), "params.seg_downscale");  // cross rule
  EXPECT_EQ(error_field({{"dog_sigma_coarse", 0.5}}), "params.dog_sigma_coarse");
  EXPECT_EQ(error_field("not an object"), "params");
  EXPECT_EQ(error_field({{"coarse_d", 0}}), "(accepted)");  // 0 = off besides odd ≥ 3
  EXPECT_EQ(error_field({{"coarse_d", 1}}), "params.coarse_d");
}

TEST(ParamTable, RangeTextSaysWhatIsAllowed) {
  EXPECT_EQ(odd_at_least(3).text(), "≥ 3, odd");
  EXPECT_EQ(or_off(odd_at_least(3)).text(), "0 (off) or ≥ 3, odd");
  EXPECT_EQ((Range{0, 1, false, true}).text(), "[0, 1)");
  EXPECT_EQ(above(0).text(), "> 0");
  EXPECT_FALSE(above(0).contains(0));
  EXPECT_TRUE(between(1, 4).contains(4));
  EXPECT_FALSE(at_least(0).contains(std::numeric_limits<double>::quiet_NaN()));
}

}  // namespace
}  // namespace psfcam::pipeline
