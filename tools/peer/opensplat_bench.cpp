// Times OpenSplat's CPU rasterizer on a scene written by
// `skelgs bench render --save-scene DIR`, the way `skelgs bench render` times ours:
// V views per step, the forward of every view, then one backward of all of them against
// the same dense upstream gradient, after two warm-up steps.
//
// This file is ours; it only calls OpenSplat's public CPU functions
// (ProjectGaussiansCPU, SphericalHarmonicsCPU, RasterizeGaussiansCPU) in the order its
// model's CPU forward does. OpenSplat itself (AGPL-3.0) is built outside this repository
// by tools/peer/opensplat.sh and never copied into it.
//
// usage: opensplat_bench DIR VIEWS ITERS [OUT.ppm]
//
// The scene's cameras must have the principal point at the image centre (OpenSplat's
// CPU projection assumes it), and its PLY float properties only.

#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include "project_gaussians.hpp"
#include "rasterize_gaussians.hpp"
#include "spherical_harmonics.hpp"

using torch::indexing::None;
using torch::indexing::Slice;

struct Scene {
    torch::Tensor means, logScales, quats, logitOpacities, featuresDc, featuresRest;
    int shDegree = 0;
};

// A binary little-endian 3DGS PLY whose vertex properties are all floats (what
// `skelgs` writes).
Scene readPly(const std::string &path) {
    std::ifstream in(path, std::ios::binary);
    if (!in) throw std::runtime_error("cannot open " + path);
    std::string line;
    std::vector<std::string> names;
    long count = -1;
    while (std::getline(in, line)) {
        std::istringstream words(line);
        std::string first;
        words >> first;
        if (first == "format" && line.find("binary_little_endian") == std::string::npos)
            throw std::runtime_error(path + ": not a binary little-endian PLY");
        if (first == "element") {
            std::string name;
            words >> name >> count;
            if (name != "vertex") throw std::runtime_error(path + ": unexpected element " + name);
        }
        if (first == "property") {
            std::string type, name;
            words >> type >> name;
            if (type != "float") throw std::runtime_error(path + ": property " + name + " is not float");
            names.push_back(name);
        }
        if (first == "end_header") break;
    }
    if (count <= 0 || names.empty()) throw std::runtime_error(path + ": no vertices");
    const long stride = static_cast<long>(names.size());
    std::vector<float> data(static_cast<size_t>(count * stride));
    in.read(reinterpret_cast<char *>(data.data()), static_cast<std::streamsize>(data.size() * 4));
    if (!in) throw std::runtime_error(path + ": truncated");
    torch::Tensor all = torch::from_blob(data.data(), {count, stride}).clone();
    auto column = [&](const std::string &name) {
        for (long j = 0; j < stride; j++)
            if (names[j] == name) return all.index({Slice(), j});
        throw std::runtime_error(path + ": no property " + name);
    };
    auto columns = [&](const std::string &prefix, int n) {
        std::vector<torch::Tensor> cs;
        for (int j = 0; j < n; j++) cs.push_back(column(prefix + std::to_string(j)));
        return torch::stack(cs, -1);
    };
    int rest = 0;
    for (auto &n : names)
        if (n.rfind("f_rest_", 0) == 0) rest++;
    if (rest != 0 && rest != 9 && rest != 24 && rest != 45)
        throw std::runtime_error(path + ": " + std::to_string(rest) +
                                 " f_rest properties, not those of SH degree 0-3");
    Scene s;
    s.shDegree = rest == 0 ? 0 : rest == 9 ? 1 : rest == 24 ? 2 : 3;
    s.means = torch::stack({column("x"), column("y"), column("z")}, -1).contiguous();
    s.logScales = columns("scale_", 3).contiguous();
    s.quats = columns("rot_", 4).contiguous();
    s.logitOpacities = column("opacity").unsqueeze(-1).contiguous();
    s.featuresDc = columns("f_dc_", 3).contiguous();
    // The PLY holds f_rest channel by channel; OpenSplat wants [N, coefficients, 3].
    const int k = rest / 3;
    s.featuresRest = k == 0 ? torch::zeros({count, 0, 3})
                            : columns("f_rest_", rest).reshape({count, 3, k}).transpose(1, 2).contiguous();
    return s;
}

struct View {
    int width, height;
    float fx, fy, cx, cy;
    torch::Tensor viewMat, centre;
};

View readCamera(const std::string &path) {
    std::ifstream in(path);
    if (!in) throw std::runtime_error("cannot open " + path);
    nlohmann::json j = nlohmann::json::parse(in);
    View v{j["width"], j["height"], j["fx"], j["fy"], j["cx"], j["cy"], {}, {}};
    // OpenSplat's CPU projection places the means with its projection matrix only, which
    // has the principal point at the image centre.
    if (std::abs(v.cx - 0.5f * v.width) > 1e-3f || std::abs(v.cy - 0.5f * v.height) > 1e-3f)
        throw std::runtime_error(path + ": the principal point is not the image centre, "
                                        "which OpenSplat's CPU projection assumes");
    std::vector<float> m;
    for (auto &row : j["world_to_camera"])
        for (auto &x : row) m.push_back(x.get<float>());
    // Our world_to_camera has OpenCV axes, as OpenSplat's view matrix after its flip.
    v.viewMat = torch::from_blob(m.data(), {4, 4}).clone();
    torch::Tensor r = v.viewMat.index({Slice(None, 3), Slice(None, 3)});
    torch::Tensor t = v.viewMat.index({Slice(None, 3), 3});
    v.centre = -torch::matmul(r.transpose(0, 1), t);
    return v;
}

torch::Tensor projectionMatrix(float zNear, float zFar, float fovX, float fovY) {
    const float t = zNear * std::tan(0.5f * fovY), r = zNear * std::tan(0.5f * fovX);
    return torch::tensor({{zNear / r, 0.0f, 0.0f, 0.0f},
                          {0.0f, zNear / t, 0.0f, 0.0f},
                          {0.0f, 0.0f, (zFar + zNear) / (zFar - zNear), -zFar * zNear / (zFar - zNear)},
                          {0.0f, 0.0f, 1.0f, 0.0f}});
}

// One view's image, as OpenSplat's model renders it on the CPU.
torch::Tensor render(const Scene &s, const torch::Tensor &features, const View &v,
                     const torch::Tensor &background) {
    const float fovX = 2.0f * std::atan(v.width / (2.0f * v.fx));
    const float fovY = 2.0f * std::atan(v.height / (2.0f * v.fy));
    torch::Tensor projMat = projectionMatrix(0.001f, 1000.0f, fovX, fovY);
    auto p = ProjectGaussiansCPU::apply(s.means, torch::exp(s.logScales), 1,
                                        s.quats / s.quats.norm(2, {-1}, true), v.viewMat,
                                        torch::matmul(projMat, v.viewMat), v.fx, v.fy, v.cx, v.cy,
                                        v.height, v.width);
    torch::Tensor viewDirs = s.means.detach() - v.centre.unsqueeze(0);
    viewDirs = viewDirs / viewDirs.norm(2, {-1}, true);
    torch::Tensor rgbs = SphericalHarmonicsCPU::apply(s.shDegree, viewDirs, features);
    rgbs = torch::clamp_min(rgbs + 0.5f, 0.0f);
    torch::Tensor rgb = RasterizeGaussiansCPU::apply(p[0], p[1], p[2], rgbs,
                                                     torch::sigmoid(s.logitOpacities), p[3], p[4],
                                                     v.height, v.width, background);
    return torch::clamp_max(rgb, 1.0f);
}

void writePpm(const std::string &path, const torch::Tensor &img) {
    torch::Tensor bytes = (img.clamp(0.0f, 1.0f) * 255.0f).round().to(torch::kUInt8).contiguous();
    std::ofstream out(path, std::ios::binary);
    out << "P6\n" << img.size(1) << " " << img.size(0) << "\n255\n";
    out.write(reinterpret_cast<const char *>(bytes.data_ptr<uint8_t>()), bytes.numel());
}

int run(int argc, char **argv) {
    if (argc < 4) {
        std::cerr << "usage: opensplat_bench DIR VIEWS ITERS [OUT.ppm]\n";
        return 2;
    }
    const std::string dir = argv[1];
    const int views = std::stoi(argv[2]), iters = std::stoi(argv[3]);
    if (views < 1 || iters < 1) throw std::runtime_error("VIEWS and ITERS must be at least 1");
    Scene s = readPly(dir + "/gaussians.ply");
    std::vector<View> cams;
    for (int v = 0; v < views; v++) {
        char name[32];
        std::snprintf(name, sizeof name, "/camera_%02d.json", v);
        cams.push_back(readCamera(dir + name));
    }
    for (torch::Tensor *t : {&s.means, &s.logScales, &s.quats, &s.logitOpacities, &s.featuresDc, &s.featuresRest})
        t->set_requires_grad(true);
    torch::Tensor background = torch::ones({3});
    // The upstream RGB gradient of `skelgs bench render`: ((i mod 7) - 3) / 10 over the
    // interleaved values. (Ours also gets an alpha gradient; OpenSplat's rasterizer has
    // no alpha output, and its backward is given zeros for it.)
    std::vector<torch::Tensor> upstream;
    for (auto &c : cams) {
        torch::Tensor i = torch::arange(static_cast<long>(c.height) * c.width * 3);
        upstream.push_back(((i % 7).to(torch::kFloat32) - 3.0f).mul(0.1f).reshape({c.height, c.width, 3}));
    }
    double fwd = 0.0, bwd = 0.0;
    for (int iter = 0; iter < iters + 2; iter++) {
        for (torch::Tensor *t : {&s.means, &s.logScales, &s.quats, &s.logitOpacities, &s.featuresDc, &s.featuresRest})
            if (t->grad().defined()) t->mutable_grad().zero_();
        auto t0 = std::chrono::steady_clock::now();
        torch::Tensor features = torch::cat({s.featuresDc.index({Slice(), None, Slice()}), s.featuresRest}, 1);
        std::vector<torch::Tensor> images;
        for (auto &c : cams) images.push_back(render(s, features, c, background));
        auto t1 = std::chrono::steady_clock::now();
        torch::Tensor loss = torch::zeros({});
        for (size_t v = 0; v < cams.size(); v++) loss = loss + (images[v] * upstream[v]).sum();
        loss.backward();
        auto t2 = std::chrono::steady_clock::now();
        if (iter >= 2) {
            fwd += std::chrono::duration<double, std::milli>(t1 - t0).count();
            bwd += std::chrono::duration<double, std::milli>(t2 - t1).count();
        }
        if (iter == 0 && argc > 4) writePpm(argv[4], images[0].detach());
    }
    std::printf("{\"forward_ms\": %.3f, \"backward_ms\": %.3f, \"gaussians\": %ld, \"views\": %d, "
                "\"threads\": %d}\n",
                fwd / iters, bwd / iters, static_cast<long>(s.means.size(0)), views,
                torch::get_num_threads());
    return 0;
}

int main(int argc, char **argv) {
    try {
        return run(argc, argv);
    } catch (const std::exception &e) {
        std::cerr << "opensplat_bench: " << e.what() << "\n";
        return 1;
    }
}
