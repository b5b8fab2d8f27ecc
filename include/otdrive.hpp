// otdrive: a header-only C++17 wrapper of the C ABI (otdrive.h). An otdrive::Engine
// owns its handle (move-only, destroyed with it); every failing call throws
// otdrive::Error, which carries the status and the library's message.
//
// Thread-safety: as the C ABI's. One Engine may be used from any thread, one call at a
// time; several Engines (one per camera) may run on several threads and share the device.
#ifndef OTDRIVE_HPP
#define OTDRIVE_HPP

#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "otdrive.h"

namespace otdrive {

/// A failed call: `status()` says which kind of failure, `what()` the library's message.
class Error : public std::runtime_error {
public:
    Error(OtdriveStatus status, const std::string &message)
        : std::runtime_error(message), status_(status) {}
    OtdriveStatus status() const noexcept { return status_; }

private:
    OtdriveStatus status_;
};

/// Throws otdrive::Error unless `s` is OTDRIVE_STATUS_OK.
inline void check(OtdriveStatus s) {
    if (s != OTDRIVE_STATUS_OK) {
        throw Error(s, otdrive_last_error());
    }
}

/// The library's version, "MAJOR.MINOR.PATCH".
inline std::string version() { return otdrive_version(); }

/// The scene marginals of a result, in the config's attribute order.
struct Scene {
    std::vector<float> weather, light, road;
};

/// An engine built for one frame size and normal source.
class Engine {
public:
    /// Loads `weights_path` and builds the engine for `options`'s frames.
    Engine(const std::string &weights_path, const OtdriveOptions &options) {
        check(otdrive_engine_create(weights_path.c_str(), &options, &handle_));
        check(otdrive_engine_info(handle_, &info_));
    }
    ~Engine() { otdrive_engine_destroy(handle_); }
    Engine(const Engine &) = delete;
    Engine &operator=(const Engine &) = delete;
    Engine(Engine &&o) noexcept : handle_(std::exchange(o.handle_, nullptr)), info_(o.info_) {}
    Engine &operator=(Engine &&o) noexcept {
        if (this != &o) {
            otdrive_engine_destroy(handle_);
            handle_ = std::exchange(o.handle_, nullptr);
            info_ = o.info_;
        }
        return *this;
    }

    /// Frame size, output counts, adapter and path.
    const OtdriveInfo &info() const noexcept { return info_; }
    std::size_t pixels() const noexcept { return std::size_t(info_.width) * info_.height; }

    /// Runs one frame; its result is what the result calls read next.
    void segment(const OtdriveFrame &frame) { check(otdrive_engine_segment(handle_, &frame)); }

    /// Submits one frame without waiting (two may be in flight) and returns its ticket.
    std::uint64_t submit(const OtdriveFrame &frame) {
        std::uint64_t ticket = 0;
        check(otdrive_engine_submit(handle_, &frame, &ticket));
        return ticket;
    }

    /// Waits for the frame of `ticket`; its result is what the result calls read next.
    void wait(std::uint64_t ticket) { check(otdrive_engine_wait(handle_, ticket)); }

    /// The traversable probability, row-major, width x height.
    std::vector<float> probability() const {
        std::vector<float> v(pixels());
        check(otdrive_result_probability(handle_, v.data(), v.size()));
        return v;
    }

    /// The traversable decision as mono8 (255 or 0), row-major, width x height.
    std::vector<std::uint8_t> mask() const {
        std::vector<std::uint8_t> v(pixels());
        check(otdrive_result_mask(handle_, v.data(), v.size()));
        return v;
    }

    /// The frame as packed RGB8 with the traversable area tinted green.
    std::vector<std::uint8_t> overlay() const {
        std::vector<std::uint8_t> v(pixels() * 3);
        check(otdrive_result_overlay(handle_, v.data(), v.size()));
        return v;
    }

    /// The scene marginals of the result.
    Scene scene() const {
        Scene s{std::vector<float>(info_.weather_count), std::vector<float>(info_.light_count),
                std::vector<float>(info_.road_count)};
        check(otdrive_result_scene(handle_, s.weather.data(), s.weather.size(), s.light.data(),
                                   s.light.size(), s.road.data(), s.road.size()));
        return s;
    }

private:
    OtdriveEngine *handle_ = nullptr;
    OtdriveInfo info_{};
};

} // namespace otdrive

#endif // OTDRIVE_HPP
