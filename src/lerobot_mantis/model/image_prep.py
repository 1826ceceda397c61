"""Every resize the policy applies to camera frames, in one place: the backbone's camera inputs, the frames ATE's
patch grid is cut from, the DVF head's target frames and the foresight metrics all come from here, so they cannot
drift apart.

The backbone's own image processor (Qwen2-VL's, on the CPU) then resizes each frame once more to a multiple of its
patch size (`smart_resize`, bicubic) before it cuts the patches; `processor_frames` reproduces that step for ATE.
"""

from torch import Tensor
from torchvision.transforms import InterpolationMode
from torchvision.transforms.v2 import functional as TF  # noqa: N812


def resize_center_crop(images: Tensor, size: int) -> Tensor:
    """(..., C, H, W) float frames with the short side resized to `size` (bilinear, antialiased) and the centre
    square cropped: the official pipeline's Resize + CenterCrop. A frame already `size` square is returned as is."""
    return TF.center_crop(TF.resize(images, [size], antialias=True), [size, size])


def processor_frames(images: Tensor, height: int, width: int) -> Tensor:
    """(B, C, h, w) frames at the (height, width) the backbone's image processor resizes them to (bicubic)."""
    if (height, width) == tuple(images.shape[-2:]):
        return images
    return TF.resize(images, [height, width], interpolation=InterpolationMode.BICUBIC, antialias=True)
