#include "psfcam/web/chart_view.hpp"

#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <string>

using namespace psfcam::web;
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

const std::string kPng = std::string("\x89PNG\r\n\x1a\n", 8) + "rest of a tiny png";

struct TempDir {
  fs::path path;
  TempDir() {
    path = fs::temp_directory_path() / ("psfcam-charts-" + std::to_string(::getpid()) + "-" +
                                        std::to_string(reinterpret_cast<std::uintptr_t>(this)));
    fs::create_directories(path / "charts");
  }
  ~TempDir() { fs::remove_all(path); }
  fs::path charts() const { return path / "charts"; }
};

void write(const fs::path& file, const std::string& bytes) { std::ofstream(file, std::ios::binary) << bytes; }

// A charts folder as the build lays it out: two charts in the index, one PNG the index does not name.
void make_charts(const fs::path& dir) {
  write(dir / "index.json", json{{"groups",
                                  {{{"group", "speed-accuracy"}, {"title", "Speed against accuracy"}},
                                   {{"group", "breakdown"}, {"title", "Where it breaks"}}}},
                                 {"charts",
                                  {{{"name", "frontier-sweep"},
                                    {"source", "frontier/sweep.png"},
                                    {"group", "speed-accuracy"},
                                    {"mode", "sweep"},
                                    {"title", "Sweep"},
                                    {"caption", "the sweep's frontier"}},
                                   {{"name", "breakdown-pair"},
                                    {"group", "breakdown"},
                                    {"mode", "coded_pair"},
                                    {"caption", "where the pair breaks"}},
                                   {{"name", "gone"}, {"group", "breakdown"}}}}}
                                .dump());
  write(dir / "frontier-sweep.png", kPng);
  write(dir / "breakdown-pair.png", kPng);
  write(dir / "extra.png", kPng);
}

json body(const Reply& r) { return json::parse(r.body); }

}  // namespace

TEST(ChartView, ListsTheIndexsChartsInOrderThenTheOthers) {
  TempDir t;
  make_charts(t.charts());
  const Reply r = ChartView(t.charts()).get("/api/charts");
  ASSERT_EQ(r.status, 200) << r.body;
  EXPECT_EQ(r.content_type, "application/json");
  const json j = body(r);
  EXPECT_TRUE(j["dir_found"]);
  ASSERT_EQ(j["charts"].size(), 3u) << j.dump();  // "gone" has no file
  EXPECT_EQ(j["charts"][0]["name"], "frontier-sweep");
  EXPECT_EQ(j["charts"][0]["url"], "/api/charts/frontier-sweep.png");
  EXPECT_EQ(j["charts"][0]["group"], "speed-accuracy");
  EXPECT_EQ(j["charts"][0]["mode"], "sweep");
  EXPECT_EQ(j["charts"][0]["caption"], "the sweep's frontier");
  EXPECT_EQ(j["charts"][0]["source"], "frontier/sweep.png");
  EXPECT_EQ(j["charts"][0]["bytes"], kPng.size());
  EXPECT_EQ(j["charts"][1]["title"], "breakdown-pair");  // no title: the name
  EXPECT_EQ(j["charts"][2]["name"], "extra");
  EXPECT_EQ(j["charts"][2]["group"], "other");
  ASSERT_EQ(j["groups"].size(), 3u);
  EXPECT_EQ(j["groups"][0]["group"], "speed-accuracy");
  EXPECT_EQ(j["groups"][2]["group"], "other");
}

TEST(ChartView, ServesAChartAsPng) {
  TempDir t;
  make_charts(t.charts());
  const Reply r = ChartView(t.charts()).get("/api/charts/frontier-sweep.png");
  ASSERT_EQ(r.status, 200) << r.body;
  EXPECT_EQ(r.content_type, "image/png");
  EXPECT_EQ(r.body, kPng);
}

TEST(ChartView, RefusesEverythingElseWithTheSameNotFound) {
  TempDir t;
  make_charts(t.charts());
  const ChartView view(t.charts());
  write(t.path / "secret.png", kPng);  // beside the folder, not in it
  fs::create_symlink(t.path / "secret.png", t.charts() / "link.png");
  fs::create_directory(t.charts() / "folder.png");
  write(t.charts() / "notes.txt", "text");
  write(t.charts() / "fake.png", "not a png at all");
  write(t.charts() / "Upper.png", kPng);
  ASSERT_EQ(::mkfifo((t.charts() / "fifo.png").c_str(), 0600), 0);
  write(t.charts() / "huge.png", kPng + std::string(kMaxChartBytes, 'x'));
  const std::string expected = ChartView::not_found().body;
  for (const char* path :
       {"/api/charts/missing.png", "/api/charts/link.png", "/api/charts/folder.png", "/api/charts/notes.txt",
        "/api/charts/fake.png", "/api/charts/Upper.png", "/api/charts/fifo.png", "/api/charts/huge.png",
        "/api/charts/index.json", "/api/charts/../secret.png", "/api/charts/sub/frontier-sweep.png",
        "/api/charts/frontier-sweep", "/api/charts/.png", "/api/charts/-x.png", "/api/charts/x.png.png/",
        "/api/chartsfrontier-sweep.png"}) {
    const Reply r = view.get(path);
    EXPECT_EQ(r.status, 404) << path;
    EXPECT_EQ(r.body, expected) << path;
  }
  // None of them is listed either.
  const json j = body(view.get("/api/charts"));
  for (const auto& c : j["charts"])
    EXPECT_TRUE(c["name"] == "frontier-sweep" || c["name"] == "breakdown-pair" || c["name"] == "extra")
        << c.dump();
}

TEST(ChartView, NoFolderIsAnEmptyList) {
  TempDir t;
  for (const fs::path& dir : {fs::path(), t.path / "nonexistent"}) {
    const ChartView view(dir);
    const json j = body(view.get("/api/charts"));
    EXPECT_FALSE(j["dir_found"]);
    EXPECT_TRUE(j["charts"].empty());
    EXPECT_EQ(view.get("/api/charts/frontier-sweep.png").status, 404);
  }
}

TEST(ChartView, NamePattern) {
  EXPECT_TRUE(chart_file_name("frontier-sweep.png"));
  EXPECT_TRUE(chart_file_name("a_1.png"));
  EXPECT_TRUE(chart_file_name(std::string(64, 'a') + ".png"));
  EXPECT_FALSE(chart_file_name(std::string(65, 'a') + ".png"));
  for (const char* bad : {"", ".png", "a.PNG", "A.png", "a.b.png", "../a.png", "a/b.png", "-a.png", "_a.png",
                          "a.png ", "a%2e.png", "a.jpg", "index.json"})
    EXPECT_FALSE(chart_file_name(bad)) << bad;
}

// The build's charts folder (docs/results/charts.json, laid out by web/CMakeLists.txt): every chart
// of the index is there and served.
TEST(ChartView, TheBuildsChartsAreServed) {
  const fs::path dir = fs::path(PSFCAM_BINARY_DIR) / "share" / "psfcam" / "charts";
  std::ifstream in(fs::path(PSFCAM_SOURCE_DIR) / "docs" / "results" / "charts.json");
  const json index = json::parse(in);
  const ChartView view(dir);
  const json j = body(view.get("/api/charts"));
  ASSERT_EQ(j["charts"].size(), index["charts"].size()) << j.dump();
  for (const auto& c : index["charts"]) {
    const Reply r = view.get("/api/charts/" + c["name"].get<std::string>() + ".png");
    EXPECT_EQ(r.status, 200) << c.dump();
    EXPECT_FALSE(c["caption"].get<std::string>().empty()) << c.dump();
  }
  for (const char* group : {"speed-accuracy", "breakdown", "calibration"})
    EXPECT_TRUE(std::any_of(j["charts"].begin(), j["charts"].end(), [&](const json& c) {
      return c["group"] == group;
    })) << group;
}
