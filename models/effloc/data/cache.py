"""Images decoded and resized once, and the torch Dataset that crops them.

Decoding a PNG or JPEG and resizing it costs more than a `tiny` training step, so
each split is decoded once into a cache of uint8 pixels at the network's resize
(the shorter side to `resize`, Pillow's antialiased bilinear, exactly torchvision's
`Resize` on a PIL image, which is what the service reproduces). Training then crops
at random, evaluation at the centre (AtLoc's protocol; no flips or rotations, which
would change the pose the image shows).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset
from torchvision import transforms
from torchvision.transforms import functional as TF

from ..pose import turned_to_look_through
from .frame import DatasetError, Frame

CACHE_VERSION = 1


def decode_rgb(path: Path, bayer: str | None = None) -> Image.Image:
    """An image file as RGB; a raw Bayer mosaic (bayer = its pattern) demosaiced."""
    if bayer:
        from .bayer import load_raw

        return Image.fromarray(load_raw(path, bayer))
    try:
        with Image.open(path) as img:
            return img.convert("RGB")
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot decode image ({e})") from None


def resize_shorter_side(rgb: Image.Image, resize: int) -> np.ndarray:
    """What torchvision's Resize(resize) makes of the image: uint8 [H, W, 3]."""
    return np.asarray(TF.resize(rgb, resize, interpolation=transforms.InterpolationMode.BILINEAR))


def centre_offsets(height: int, width: int, crop: int) -> tuple[int, int]:
    """torchvision CenterCrop's offsets: int(round((size - crop) / 2))."""
    return int(round((height - crop) / 2.0)), int(round((width - crop) / 2.0))


class ImageCache:
    """uint8 pixels of `frames` after Resize(resize), in one flat file plus an index,
    keyed by the files' names, sizes and modification times (a changed dataset is
    decoded again)."""

    def __init__(self, frames: list[Frame], resize: int, cache_dir: str | Path, progress: bool = True):
        self.frames = frames
        self.resize = resize
        cache_dir = Path(cache_dir)
        cache_dir.mkdir(parents=True, exist_ok=True)
        key = self._key(frames, resize)
        self.pixels_path = cache_dir / f"{key}.u8"
        self.index_path = cache_dir / f"{key}.json"
        if not self.index_path.is_file():
            self._build(progress)
        index = json.loads(self.index_path.read_text())
        self.shapes = [tuple(s) for s in index["shapes"]]
        self.offsets = index["offsets"]
        self.pixels = np.memmap(self.pixels_path, dtype=np.uint8, mode="r")

    @staticmethod
    def _key(frames: list[Frame], resize: int) -> str:
        h = hashlib.sha256(f"v{CACHE_VERSION} resize {resize}\n".encode())
        for f in frames:
            try:
                st = f.image.stat()
            except OSError:
                raise DatasetError(f"{f.image}: image missing") from None
            h.update(f"{f.image.resolve()} {st.st_size} {st.st_mtime_ns} {f.bayer or ''}\n".encode())
        return h.hexdigest()[:20]

    def _build(self, progress: bool) -> None:
        from tqdm import tqdm

        shapes, offsets, offset = [], [], 0
        partial = self.pixels_path.with_suffix(f".u8.{os.getpid()}.partial")
        with open(partial, "wb") as out:
            for f in tqdm(self.frames, desc=f"caching {len(self.frames)} images at {self.resize} px", unit="img",
                          disable=not progress, file=sys.stderr):
                pixels = resize_shorter_side(decode_rgb(f.image, f.bayer), self.resize)
                out.write(pixels.tobytes())
                shapes.append(list(pixels.shape))
                offsets.append(offset)
                offset += pixels.size
        # Rename last: a cache interrupted half-way is never mistaken for a whole one.
        os.replace(partial, self.pixels_path)
        tmp = self.index_path.with_suffix(f".json.{os.getpid()}.partial")
        tmp.write_text(json.dumps({"shapes": shapes, "offsets": offsets,
                                   "images": [f.name for f in self.frames]}))
        os.replace(tmp, self.index_path)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> np.ndarray:
        h, w, c = self.shapes[i]
        start = self.offsets[i]
        return np.asarray(self.pixels[start:start + h * w * c]).reshape(h, w, c)

    def centre_crop(self, i: int, crop: int) -> np.ndarray:
        img = self[i]
        top, left = centre_offsets(img.shape[0], img.shape[1], crop)
        return img[top:top + crop, left:left + crop]


class PoseDataset(Dataset):
    """(image tensor [3, crop, crop] normalised, target [6]) pairs from a cache.

    train=True: a random crop position, and ColorJitter when `color_jitter` is given;
    train=False: the centre crop, exactly the service's preprocessing.

    `max_shift` bounds how far (pixels, each way) a training crop may lie off the centre;
    None: anywhere in the image. A crop moved sideways by d pixels shows what a camera
    turned by about atan(d / f) would see, under the same pose label: on a 4:3 frame
    resized to 256 rows the free crop moves up to 42 px, ~8.6 degrees of yaw at 7-Scenes'
    focal length, noise in the rotation target of the order of the error being measured.
    `focal_px` (one per image, in the cached image's pixels) removes that noise instead
    of the shift: a training crop's rotation target becomes the camera's turned to look
    through the crop's centre (`turned_to_look_through`). The crop is then that camera's
    view up to the homography a translation leaves out: exact at the crop's centre, up
    to ~10 px off at its edges at the largest shift (8.6 degrees, f = 280 px).
    """

    def __init__(self, cache: ImageCache, targets: torch.Tensor, crop: int = 256, train: bool = False,
                 color_jitter: tuple[float, float, float, float] | None = None,
                 mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5), max_shift: int | None = None,
                 focal_px: list[float] | None = None):
        if max_shift is not None and max_shift < 0:
            raise ValueError(f"max_shift must be >= 0 or None, not {max_shift}")
        if focal_px is not None and (len(focal_px) != len(cache) or min(focal_px, default=1.0) <= 0):
            raise ValueError(f"focal_px needs one positive focal length per image ({len(cache)})")
        if len(cache) != len(targets):
            raise ValueError(f"{len(cache)} images but {len(targets)} targets")
        for i, (h, w, _) in enumerate(cache.shapes):
            if min(h, w) < crop:
                raise DatasetError(f"{cache.frames[i].image}: {w}x{h} after resizing is smaller than the "
                                   f"{crop}x{crop} crop")
        self.cache, self.targets, self.crop, self.train = cache, targets, crop, train
        self.max_shift, self.focal_px = max_shift, focal_px
        self.jitter = transforms.ColorJitter(*color_jitter) if (train and color_jitter) else None
        self.mean = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, i: int):
        img = self.cache[i]
        target = self.targets[i]
        if self.train:
            centre = centre_offsets(img.shape[0], img.shape[1], self.crop)
            top, left = (self._random_offset(img.shape[axis], centre[axis]) for axis in (0, 1))
            img = img[top:top + self.crop, left:left + self.crop]
            if self.focal_px is not None and (top, left) != centre:
                f = self.focal_px[i]
                # The crop's centre, against the centre crop's, in the cached image.
                turned = turned_to_look_through(target[3:].double(), (left - centre[1]) / f, (top - centre[0]) / f)
                target = torch.cat([target[:3], turned.to(target.dtype)])
        else:
            img = self.cache.centre_crop(i, self.crop)
        x = torch.from_numpy(np.array(img)).permute(2, 0, 1)  # a copy: the cache is read-only
        if self.jitter is not None:
            x = self.jitter(x)  # on uint8, like torchvision's PIL path, before /255
        x = (x.float() / 255.0 - self.mean) / self.std
        return x, target

    def _random_offset(self, size: int, centre: int) -> int:
        """A crop offset along one axis: uniform over the image, or within max_shift of the centre."""
        low, high = 0, size - self.crop
        if self.max_shift is not None:
            low, high = max(low, centre - self.max_shift), min(high, centre + self.max_shift)
        return int(torch.randint(low, high + 1, ()))


class TupleDataset(Dataset):
    """MapNet's training samples: for frame i, the tuple of `steps` frames `skip` apart
    centred on it (i - skip, i, i + skip for 3), clipped to i's own walk, as geomapnet's
    MF dataset builds them: (images [steps, 3, crop, crop], targets [steps, 6]). Each
    image is cropped and jittered independently by `frames`."""

    def __init__(self, frames: PoseDataset, sequences: list[str], steps: int = 3, skip: int = 10):
        if steps < 2 or skip < 1:
            raise ValueError(f"a tuple needs steps >= 2 and skip >= 1, not {steps} and {skip}")
        if len(sequences) != len(frames):
            raise ValueError(f"{len(frames)} frames but {len(sequences)} sequence names")
        self.frames, self.steps, self.skip = frames, steps, skip
        # Each frame's walk, as the [first, last] positions of its contiguous run.
        self.bounds = []
        start = 0
        for i in range(1, len(sequences) + 1):
            if i == len(sequences) or sequences[i] != sequences[start]:
                self.bounds += [(start, i - 1)] * (i - start)
                start = i
        self.offsets = [skip * (k - steps // 2) for k in range(steps)]

    def __len__(self) -> int:
        return len(self.frames)

    def members(self, i: int) -> list[int]:
        first, last = self.bounds[i]
        return [min(max(i + o, first), last) for o in self.offsets]

    def __getitem__(self, i: int):
        samples = [self.frames[j] for j in self.members(i)]
        return torch.stack([s[0] for s in samples]), torch.stack([s[1] for s in samples])
