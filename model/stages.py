"""The stage table of FFB6D, the one place the network, its configuration and its inputs read
their stages from: the seven fusions of CNN maps with point stages, the point pyramid and the
CNN map sizes (docs/training.md, "The network")."""

from dataclasses import dataclass


@dataclass(frozen=True)
class Fusion:
    """One fusion stage of FFB6D: the CNN feature map of ``stride`` S (H/S x W/S, `map_size`)
    meets the points of ``point_level`` (N_level of them, `point_pyramid`)."""

    name: str
    stride: int
    point_level: int


# The fusion stages of FFB6D in the order the network runs them: the four encoder stages
# (after each RandLA-Net sub-sampling), then the three decoder stages (the decoder's upsampled
# points). The official ffb6d.py pairs its cnn_ds_stages and cnn_up_stages with the point
# stages the same way. The one table of it: InputConfig, FFB6DConfig, the network's stages
# (kpgen.model.net.ffb6d) and FFB6DInputs.check read it from here.
FUSIONS = (
    Fusion("enc0/layer1", 4, 1),  # ResNet layer1 (stride 4 after the stem) | N_1
    Fusion("enc1/layer2", 8, 2),  # ResNet layer2                           | N_2
    Fusion("enc2/layer3+4", 8, 3),  # ResNet layer3 + layer4 (dilated, stride stays 8) | N_3
    Fusion("enc3/psp", 8, 4),  # PSPNet pyramid pooling                   | N_4
    Fusion("dec0/up_1", 4, 3),  # PSPNet up_1 (x2)                         | N_3
    Fusion("dec1/up_2", 2, 2),  # PSPNet up_2 (x2)                         | N_2
    Fusion("dec2/conv", 2, 1),  # the 1x1 convolution after up_2           | N_1
)
ENCODER_FUSIONS = 4  # FUSIONS[:4] are the encoder's, FUSIONS[4:] the decoder's
POINT_STAGES = 4  # RandLA-Net encoder stages, each sub-sampling: point levels 0..4


def point_pyramid(n_points: int, sub_sampling: int, stages: int = POINT_STAGES) -> list:
    """[N_0, ..., N_stages]: N_0 = ``n_points``, N_{i+1} = N_i // ``sub_sampling``."""
    sizes = [int(n_points)]
    for _ in range(stages):
        sizes.append(sizes[-1] // sub_sampling)
    return sizes


def map_size(height: int, width: int, stride: int) -> tuple:
    """(H_s, W_s) of the CNN map of ``stride``: ceil division."""
    return -(-height // stride), -(-width // stride)
