"""Files the reference reads and writes, with numpy and the standard library only:
safetensors, 8/16-bit RGB PNG, and the preprocessing of ORFD inputs at the network's size.
"""
import json
import struct
import zlib

import numpy as np
import torch

_DTYPES = {"F32": np.float32, "F16": np.float16, "I64": np.int64}


def read_safetensors(path):
    """{name: torch tensor}; BF16 is widened to float32."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    header.pop("__metadata__", None)
    out = {}
    for k, v in header.items():
        raw = data[v["data_offsets"][0]:v["data_offsets"][1]]
        if v["dtype"] == "BF16":
            a = (np.frombuffer(raw, np.uint16).astype(np.uint32) << 16).view(np.float32)
        else:
            a = np.frombuffer(raw, _DTYPES[v["dtype"]])
        out[k] = torch.from_numpy(a.reshape(v["shape"]).copy())
    return out


def write_safetensors(path, tensors, metadata=None):
    names = {np.dtype(v): k for k, v in _DTYPES.items()}
    header, blobs, offset = {}, [], 0
    if metadata:
        header["__metadata__"] = metadata
    for k, t in tensors.items():
        a = np.ascontiguousarray(t.detach().cpu().numpy())
        b = a.tobytes()
        header[k] = {"dtype": names[a.dtype], "shape": list(a.shape), "data_offsets": [offset, offset + len(b)]}
        blobs.append(b)
        offset += len(b)
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def load_state_dict(path):
    """A tqt checkpoint: `.pth` (torch.save; weights at the top level or under
    `state_dict`) or `.safetensors`; `module.` prefixes dropped."""
    if str(path).endswith(".safetensors"):
        sd = read_safetensors(path)
    else:
        sd = torch.load(path, map_location="cpu", weights_only=True)
        sd = sd.get("state_dict", sd)
    return {k.removeprefix("module."): v.float() if v.is_floating_point() else v for k, v in sd.items()}


def _chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def write_png(path, image):
    """image: [H, W, 3] uint8 or uint16 (RGB, as PNG stores it); filter 0 on every row."""
    h, w, _ = image.shape
    depth = 16 if image.dtype == np.uint16 else 8
    rows = image.astype(">u2" if depth == 16 else np.uint8).reshape(h, -1).view(np.uint8)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], 1).tobytes()
    ihdr = struct.pack(">IIBBBBB", w, h, depth, 2, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(raw, 9)) + _chunk(b"IEND", b""))


def _unfilter(ft, line, prev, bpp):
    """One PNG row's filter undone (lists of ints); Sub, Average and Paeth read the
    reconstructed byte bpp to the left."""
    if ft == 0:
        return line
    if ft == 2:
        return [(x + p) & 255 for x, p in zip(line, prev)]
    cur = list(line)
    for i in range(len(cur)):
        a = cur[i - bpp] if i >= bpp else 0
        b = prev[i]
        if ft == 1:
            pred = a
        elif ft == 3:
            pred = (a + b) >> 1
        else:
            c = prev[i - bpp] if i >= bpp else 0
            p = a + b - c
            pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
            pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
        cur[i] = (cur[i] + pred) & 255
    return cur


def read_png(path):
    """An 8- or 16-bit RGB PNG (non-interlaced) as [H, W, 3] uint8 / uint16, channels as
    stored (R, G, B)."""
    with open(path, "rb") as f:
        data = f.read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG"
    pos, idat = 8, b""
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", body)
            assert color == 2 and interlace == 0 and depth in (8, 16), f"{path}: only RGB PNGs"
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    bpp = 3 * depth // 8
    stride = w * bpp
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, stride + 1)
    rows, prev = [], [0] * stride
    for y in range(h):
        prev = _unfilter(raw[y, 0], raw[y, 1:].tolist(), prev, bpp)
        rows.append(prev)
    out = np.array(rows, np.uint8)
    b = out.reshape(h, w, bpp)
    if depth == 16:
        return (b[..., 0::2].astype(np.uint16) << 8 | b[..., 1::2]).reshape(h, w, 3)
    return b


def preprocess(rgb, normal, c):
    """The network's inputs from an ORFD frame already at the network's size:
    RGB uint8 [S, S, 3] -> (x - mean) / std, [3, S, S]; the 16-bit normal PNG -> /65535 with
    channel c taken from the PNG's channel 2-c (the authors load it with OpenCV, BGR)."""
    s = c.image_size
    for what, a in (("rgb", rgb), ("normal", normal)):
        if a.shape[:2] != (s, s):
            raise SystemExit(f"{what} is {a.shape[1]}x{a.shape[0]}: the reference takes inputs at "
                             f"{s}x{s}; resize with OpenCV first (INTER_LINEAR for RGB, INTER_NEAREST for normals)")
    x = torch.from_numpy(rgb.astype(np.float32)).permute(2, 0, 1)
    x = (x - torch.tensor(c.rgb_mean)[:, None, None]) / torch.tensor(c.rgb_std)[:, None, None]
    n = torch.from_numpy(normal[..., ::-1].astype(np.float32) / 65535.0).permute(2, 0, 1).contiguous()
    return x, n
