// The shape of a ROS 2 perception node without ROS: frames arrive one after another,
// each is submitted as it comes and the one before it is collected, so two frames are
// in flight and the upload and read-back of one overlap the GPU work of the other.
//
//   camera_loop WEIGHTS FOLDER WIDTH HEIGHT STRIDE FX FY CX CY
//
// FOLDER holds frame_NNN.bgr (HEIGHT rows of STRIDE bytes, BGR8 first in each row) and
// frame_NNN.u16 (HEIGHT x WIDTH little-endian uint16, 1/256 m). For each frame it writes
// frame_NNN.mask.pgm (mono8: 255 traversable) and frame_NNN.overlay.ppm (RGB8).
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <deque>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <iterator>
#include <string>
#include <vector>

#include "otdrive.hpp"

namespace fs = std::filesystem;

namespace {

std::vector<std::uint8_t> read_file(const fs::path &p) {
    std::ifstream f(p, std::ios::binary);
    if (!f) {
        throw std::runtime_error("cannot read " + p.string());
    }
    return {std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>()};
}

void write_netpbm(const fs::path &p, const char *magic, unsigned w, unsigned h,
                  const std::vector<std::uint8_t> &px) {
    std::ofstream f(p, std::ios::binary);
    f << magic << "\n" << w << " " << h << "\n255\n";
    f.write(reinterpret_cast<const char *>(px.data()), std::streamsize(px.size()));
    if (!f) {
        throw std::runtime_error("cannot write " + p.string());
    }
}

// A frame in flight. The library reads a frame's buffers during submit, so the
// camera's buffers may be reused as soon as it returns.
struct InFlight {
    std::string name;
    std::uint64_t ticket = 0;
};

} // namespace

int main(int argc, char **argv) {
    if (argc != 10) {
        std::cerr << "usage: " << argv[0] << " WEIGHTS FOLDER WIDTH HEIGHT STRIDE FX FY CX CY\n";
        return 2;
    }
    try {
        const fs::path folder = argv[2];
        OtdriveOptions opt{};
        opt.width = unsigned(std::atoi(argv[3]));
        opt.height = unsigned(std::atoi(argv[4]));
        const std::size_t stride = std::size_t(std::atol(argv[5]));
        opt.normals = OTDRIVE_NORMALS_DEPTH;
        opt.fx = std::strtof(argv[6], nullptr);
        opt.fy = std::strtof(argv[7], nullptr);
        opt.cx = std::strtof(argv[8], nullptr);
        opt.cy = std::strtof(argv[9], nullptr);
        opt.d2nt = OTDRIVE_D2NT_V3;
        otdrive::Engine engine(argv[1], opt);
        std::cout << "otdrive " << otdrive::version() << " on " << engine.info().adapter << "\n";

        std::vector<std::string> names;
        for (const auto &e : fs::directory_iterator(folder)) {
            if (e.path().extension() == ".bgr") {
                names.push_back(e.path().stem().string());
            }
        }
        std::sort(names.begin(), names.end());

        // Collects the oldest frame in flight and writes its masks.
        std::deque<InFlight> in_flight;
        auto collect = [&]() {
            const InFlight &c = in_flight.front();
            engine.wait(c.ticket);
            write_netpbm(folder / (c.name + ".mask.pgm"), "P5", opt.width, opt.height, engine.mask());
            write_netpbm(folder / (c.name + ".overlay.ppm"), "P6", opt.width, opt.height,
                         engine.overlay());
            in_flight.pop_front();
        };
        std::vector<std::uint16_t> depth;
        for (const auto &name : names) {
            // What a driver callback would hand over: colour rows with padding, and depth.
            const auto bgr = read_file(folder / (name + ".bgr"));
            const auto raw = read_file(folder / (name + ".u16"));
            depth.resize(raw.size() / 2);
            for (std::size_t i = 0; i < depth.size(); i++) {
                depth[i] = std::uint16_t(raw[2 * i] | (raw[2 * i + 1] << 8));
            }
            OtdriveFrame f{};
            f.width = opt.width;
            f.height = opt.height;
            f.color = bgr.data();
            f.color_stride = stride;
            f.color_format = OTDRIVE_PIXEL_FORMAT_BGR8;
            f.depth = depth.data();
            f.depth_stride = opt.width;
            f.depth_format = OTDRIVE_DEPTH_FORMAT_U16_ORFD;
            if (in_flight.size() == 2) {
                collect();
            }
            in_flight.push_back({name, engine.submit(f)});
        }
        while (!in_flight.empty()) {
            collect();
        }
        std::cout << names.size() << " frames\n";

        // A ticket already collected is an error, thrown with the library's message.
        try {
            engine.wait(1);
        } catch (const otdrive::Error &e) {
            std::cout << "caught: " << e.what() << " (status " << int(e.status()) << ")\n";
        }
    } catch (const std::exception &e) {
        std::cerr << "error: " << e.what() << "\n";
        return 1;
    }
    return 0;
}
