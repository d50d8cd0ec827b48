// The C API from C++ (docs/c-api.md): the same flow as examples/c/cobevmoe_example.c, with
// the handles owned by unique_ptr and each failure thrown with its message.
//
//   cobevmoe_example_cpp WEIGHTS SCENE OUT
#include <cstdint>
#include <fstream>
#include <iostream>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "cobevmoe.h"

namespace {

void check(cbm_status s, const char *what) {
  if (s != CBM_OK)
    throw std::runtime_error(std::string(what) + " failed (status " + std::to_string(s) +
                             "): " + cbm_last_error());
}

struct EngineFree {
  void operator()(cbm_engine *e) const { cbm_engine_destroy(e); }
};
struct SceneFree {
  void operator()(cbm_scene *s) const { cbm_scene_destroy(s); }
};
struct FrameFree {
  void operator()(cbm_frame *f) const { cbm_frame_destroy(f); }
};

constexpr uint32_t kEgoId = 10;
constexpr int64_t kFrameTimeUs = 5000000;

}  // namespace

int main(int argc, char **argv) try {
  if (argc != 4) {
    std::cerr << "usage: " << argv[0] << " WEIGHTS SCENE OUT\n";
    return 2;
  }
  cbm_engine *raw_engine = nullptr;
  check(cbm_engine_create(argv[1], nullptr, &raw_engine), "cbm_engine_create");
  std::unique_ptr<cbm_engine, EngineFree> engine(raw_engine);

  cbm_scene *raw_scene = nullptr;
  check(cbm_scene_open(argv[2], &raw_scene), "cbm_scene_open");
  std::unique_ptr<cbm_scene, SceneFree> scene(raw_scene);
  uint32_t agents = 0;
  check(cbm_scene_agents(scene.get(), &agents), "cbm_scene_agents");

  // The others' messages: size first, then the bytes into a buffer of that size.
  std::vector<std::vector<uint8_t>> bytes;
  for (uint32_t i = 1; i < agents; i++) {
    cbm_agent a;
    check(cbm_scene_agent(scene.get(), i, &a), "cbm_scene_agent");
    size_t len = 0;
    check(cbm_message_from_map(engine.get(), a.map, a.map_len, kEgoId + i, a.pose,
                               kFrameTimeUs - 20000, CBM_ENCODING_F32, nullptr, 0, &len),
          "sizing a message");
    bytes.emplace_back(len);
    check(cbm_message_from_map(engine.get(), a.map, a.map_len, kEgoId + i, a.pose,
                               kFrameTimeUs - 20000, CBM_ENCODING_F32, bytes.back().data(), len,
                               &len),
          "cbm_message_from_map");
  }
  std::vector<cbm_message> messages;
  for (auto &b : bytes) messages.push_back(cbm_message{b.data(), b.size()});

  cbm_agent own;
  check(cbm_scene_agent(scene.get(), 0, &own), "cbm_scene_agent");
  cbm_ego ego{};
  ego.agent_id = kEgoId;
  for (int k = 0; k < 6; k++) ego.pose[k] = own.pose[k];
  ego.time_us = kFrameTimeUs;
  ego.map = own.map;
  ego.map_len = own.map_len;

  cbm_frame *raw_frame = nullptr;
  check(cbm_run_frame(engine.get(), &ego, messages.data(), messages.size(),
                      CBM_DEFAULT_MAX_AGE_US, &raw_frame),
        "cbm_run_frame");
  std::unique_ptr<cbm_frame, FrameFree> frame(raw_frame);

  cbm_frame_summary info;
  check(cbm_frame_info(frame.get(), &info), "cbm_frame_info");
  for (uint32_t i = 0; i < info.receipts; i++) {
    cbm_receipt r;
    check(cbm_frame_receipt(frame.get(), i, &r), "cbm_frame_receipt");
    std::cout << "message " << i << " from agent " << r.agent_id << ": " << r.text << "\n";
  }
  std::ofstream out(argv[3], std::ios::binary);
  for (uint32_t h = 0; h < info.heads; h++) {
    size_t len = 0;
    check(cbm_frame_class_map(frame.get(), h, nullptr, 0, &len), "sizing a class map");
    std::vector<uint8_t> map(len);
    check(cbm_frame_class_map(frame.get(), h, map.data(), map.size(), &len),
          "cbm_frame_class_map");
    out.write(reinterpret_cast<const char *>(map.data()), static_cast<std::streamsize>(len));
  }
  out.close();
  if (!out) throw std::runtime_error(std::string("writing ") + argv[3]);
  std::cout << "fused " << info.slots_used << " slots; class maps written to " << argv[3] << "\n";
  return 0;
} catch (const std::exception &e) {
  std::cerr << e.what() << "\n";
  return 1;
}
