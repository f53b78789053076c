"""Writes testdata/segment/: a tiny random ONNX graph built like ISNet's export (f16
weights with casts around the f32 Resize, dilated convolutions, ceil-mode max pooling,
Resize to a size computed by Shape/Slice/Concat, side outputs, nodes stored out of
topological order as that export does) and ONNX Runtime's output on a fixed input.

    pip install onnx onnxruntime safetensors numpy
    python3 tools/make_onnx_fixture.py
"""
import pathlib

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper
from safetensors.numpy import save_file

OUT = pathlib.Path(__file__).resolve().parent.parent / "testdata" / "segment"
rng = np.random.default_rng(7)


def weight(name, *shape, dtype=np.float16):
    return numpy_helper.from_array((rng.standard_normal(shape) * 0.3).astype(dtype), name)


def const(name, values):
    return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(np.array(values, dtype=np.int64)))


def conv(name, x, w, b, out, stride=1, dilation=1, pad=1):
    return helper.make_node(
        "Conv", [x, w, b], [out], name=name, kernel_shape=[3, 3], strides=[stride, stride],
        dilations=[dilation, dilation], pads=[pad] * 4, group=1)


nodes = [
    conv("c1", "x16", "w1", "b1", "h1", stride=2),
    helper.make_node("Relu", ["h1"], ["r1"], name="relu1"),
    # Declared after its user, as the f16 export does.
    helper.make_node("Cast", ["input"], ["x16"], name="cast_in", to=TensorProto.FLOAT16),
    conv("c2", "r1", "w2", "b2", "h2", dilation=2, pad=2),
    helper.make_node("Relu", ["h2"], ["r2"], name="relu2"),
    helper.make_node("MaxPool", ["r2"], ["p2"], name="pool", kernel_shape=[2, 2], strides=[2, 2], pads=[0] * 4, ceil_mode=1),
    conv("c3", "p2", "w3", "b3", "h3", dilation=4, pad=4),
    helper.make_node("Relu", ["h3"], ["r3"], name="relu3"),
    # Upsample r3 to r2's size: sizes = concat(shape(r3)[:2], shape(r2)[2:]).
    helper.make_node("Shape", ["r3"], ["s3"], name="shape3"),
    const("zero", [0]), const("two", [2]), const("four", [4]),
    helper.make_node("Slice", ["s3", "zero", "two", "zero"], ["nc"], name="slice_nc"),
    helper.make_node("Shape", ["r2"], ["s2"], name="shape2"),
    helper.make_node("Slice", ["s2", "two", "four", "zero"], ["hw"], name="slice_hw"),
    helper.make_node("Concat", ["nc", "hw"], ["sizes"], name="sizes", axis=0),
    helper.make_node("Cast", ["r3"], ["r3f"], name="cast_r3", to=TensorProto.FLOAT),
    helper.make_node("Resize", ["r3f", "", "", "sizes"], ["u3f"], name="up", mode="linear",
                     coordinate_transformation_mode="half_pixel", nearest_mode="floor", cubic_coeff_a=-0.75),
    helper.make_node("Cast", ["u3f"], ["u3"], name="cast_u3", to=TensorProto.FLOAT16),
    helper.make_node("Concat", ["u3", "r2"], ["cat"], name="cat", axis=1),
    conv("c4", "cat", "w4", "b4", "h4"),
    helper.make_node("Add", ["h4", "bias4"], ["a4"], name="add"),
    helper.make_node("Cast", ["a4"], ["a4f"], name="cast_a4", to=TensorProto.FLOAT),
    helper.make_node("Sigmoid", ["a4f"], ["mask"], name="sigmoid"),
    helper.make_node("Sigmoid", ["h3"], ["side16"], name="side_sigmoid"),
    helper.make_node("Cast", ["side16"], ["side"], name="cast_side", to=TensorProto.FLOAT),
]
initializers = [
    weight("w1", 4, 3, 3, 3), weight("b1", 4),
    weight("w2", 6, 4, 3, 3), weight("b2", 6),
    weight("w3", 6, 6, 3, 3), weight("b3", 6),
    weight("w4", 1, 12, 3, 3), weight("b4", 1),
    weight("bias4", 1, 1, 1, 1),
]
graph = helper.make_graph(
    nodes, "isnet_like", [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, 30, 30])],
    [helper.make_tensor_value_info("mask", TensorProto.FLOAT, [1, 1, 15, 15]),
     helper.make_tensor_value_info("side", TensorProto.FLOAT, [1, 6, 8, 8])],
    initializers)
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 15)])
model.ir_version = 8
OUT.mkdir(parents=True, exist_ok=True)
onnx.save(model, OUT / "isnet_like.onnx")

x = rng.random((1, 3, 30, 30), dtype=np.float32) - 0.5
session = ort.InferenceSession(str(OUT / "isnet_like.onnx"), providers=["CPUExecutionProvider"])
mask, side = session.run(None, {"input": x})
save_file({"input": x, "mask": mask.astype(np.float32), "side": side.astype(np.float32)},
          str(OUT / "isnet_like_io.safetensors"))
print("wrote", OUT, mask.shape, side.shape)
