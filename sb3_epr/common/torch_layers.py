"""
Per-step features extractors for image observations.

EPR applies one features extractor, with shared weights, to every step of the history window (see
:meth:`sb3_epr.epr.policies.EPRPolicy.history_features`). SB3's ``NatureCNN`` (8x8/4, 4x4/2, 3x3/1 convolutions)
needs images of at least 36x36 and has ~1.7M weights at 84x84; the extractors here work at any size (from 8x8)
and are cheaper on a CPU:

- :class:`SmallCNN`: three 3x3 convolutions (stride 2, 2, 1, padding 1), then a linear layer, LayerNorm and tanh
  (the output normalisation of SAC-AE / DrQ encoders)
- :class:`SmallCombinedExtractor`: SB3's ``CombinedExtractor`` with :class:`SmallCNN` for the image keys of a Dict
  space (vector keys are flattened), e.g. ``{"image", "goal"}`` of ``FetchReachPixels-v4``

Usage::

    EPR("CnnPolicy", "FetchReachPixelsImage-v4", policy_kwargs=dict(features_extractor_class=SmallCNN))
    EPR("MultiInputPolicy", "FetchReachPixels-v4", policy_kwargs=dict(features_extractor_class=SmallCombinedExtractor))
"""

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.type_aliases import TensorDict
from torch import nn

# NatureCNN's 8x8/4, 4x4/2 and 3x3/1 convolutions need at least this many pixels per side
NATURE_CNN_MIN_SIZE = 36


class SmallCNN(BaseFeaturesExtractor):
    """
    A small convolutional encoder for channel-first images of any size >= 8x8.

    Three 3x3 convolutions with ``n_channels`` channels, strides 2, 2 and 1 and padding 1 (so an HxW image becomes
    ``ceil(ceil(H/2)/2) x ceil(ceil(W/2)/2)``), ReLU, then ``Linear -> LayerNorm -> tanh`` to ``features_dim``.

    :param observation_space: a channel-first image space ``Box(0, 255, (C, H, W), uint8)`` (or a float image
        space with ``normalized_image=True``)
    :param features_dim: number of output features
    :param n_channels: channels of every convolution
    :param normalized_image: whether the images are already normalized (disables SB3's dtype and bounds checks;
        it only checks that the space is a 3-D Box)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        features_dim: int = 64,
        n_channels: int = 32,
        normalized_image: bool = False,
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or not is_image_space(
            observation_space, check_channels=False, normalized_image=normalized_image
        ):
            raise ValueError(
                "SmallCNN needs a channel-first image space Box(0, 255, (C, H, W), uint8) (or a 3-D float Box with "
                f"normalized_image=True), got {observation_space}"
            )
        n_input_channels, height, width = observation_space.shape
        if min(height, width) < 8:
            raise ValueError(
                f"SmallCNN needs images of at least 8x8, got {height}x{width} (observation_space {observation_space})"
            )
        if features_dim < 1 or n_channels < 1:
            raise ValueError(f"features_dim and n_channels must be positive, got {features_dim} and {n_channels}")
        super().__init__(observation_space, features_dim)
        self.cnn = nn.Sequential(
            nn.Conv2d(n_input_channels, n_channels, kernel_size=3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(n_channels, n_channels, kernel_size=3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(n_channels, n_channels, kernel_size=3, stride=1, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with th.no_grad():
            n_flatten = self.cnn(th.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flatten, features_dim), nn.LayerNorm(features_dim), nn.Tanh())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """
        :param observations: ``(N, C, H, W)`` images, already scaled to [0, 1] by ``preprocess_obs``
        :return: ``(N, features_dim)``
        """
        return self.linear(self.cnn(observations))


class SmallCombinedExtractor(CombinedExtractor):
    """
    SB3's ``CombinedExtractor`` for Dict spaces with :class:`SmallCNN` (instead of NatureCNN) for each image key;
    the other keys are flattened, and all the features are concatenated.

    It subclasses ``CombinedExtractor`` so that SB3 passes ``normalized_image=True`` when the policy is built with
    ``normalize_images=False``.

    :param observation_space: a Dict space
    :param cnn_output_dim: number of features of each image key
    :param n_channels: channels of the convolutions of each :class:`SmallCNN`
    :param normalized_image: whether the images are already normalized (see :class:`SmallCNN`)
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        cnn_output_dim: int = 64,
        n_channels: int = 32,
        normalized_image: bool = False,
    ) -> None:
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"SmallCombinedExtractor needs a Dict observation space, got {observation_space}")
        # Skip CombinedExtractor.__init__, which builds a NatureCNN per image key
        BaseFeaturesExtractor.__init__(self, observation_space, features_dim=1)
        extractors: dict[str, nn.Module] = {}
        total_concat_size = 0
        for key, subspace in observation_space.spaces.items():
            if is_image_space(subspace, normalized_image=normalized_image):
                assert isinstance(subspace, spaces.Box)
                extractors[key] = SmallCNN(subspace, cnn_output_dim, n_channels, normalized_image=normalized_image)
                total_concat_size += cnn_output_dim
            else:
                extractors[key] = nn.Flatten()
                total_concat_size += get_flattened_obs_dim(subspace)
        self.extractors = nn.ModuleDict(extractors)
        self._features_dim = total_concat_size

    def forward(self, observations: TensorDict) -> th.Tensor:
        """
        :param observations: a dict of ``(N, *shape)`` tensors
        :return: ``(N, features_dim)``, the features of every key concatenated in the order of the space
        """
        return th.cat([extractor(observations[key]) for key, extractor in self.extractors.items()], dim=1)


def check_image_size(observation_space: spaces.Space, features_extractor_class: type[BaseFeaturesExtractor]) -> None:
    """
    Raise a clear ``ValueError`` before building SB3's ``NatureCNN`` (directly, or inside ``CombinedExtractor``) on
    images smaller than 36x36, where it would fail deep inside a convolution.

    :param observation_space: the per-step observation space
    :param features_extractor_class: the per-step features extractor class of the policy
    """
    if issubclass(features_extractor_class, NatureCNN):
        images = {"observation": observation_space}
        alternative = "SmallCNN"
    elif issubclass(features_extractor_class, CombinedExtractor) and not issubclass(
        features_extractor_class, SmallCombinedExtractor
    ):
        images = dict(observation_space.spaces) if isinstance(observation_space, spaces.Dict) else {}
        alternative = "SmallCombinedExtractor"
    else:
        return
    for key, space in images.items():
        if isinstance(space, spaces.Box) and len(space.shape) == 3 and min(space.shape[1:]) < NATURE_CNN_MIN_SIZE:
            raise ValueError(
                f"{features_extractor_class.__name__} (NatureCNN) needs images of at least "
                f"{NATURE_CNN_MIN_SIZE}x{NATURE_CNN_MIN_SIZE}, but the {key} space is {space}. Use a larger image, or "
                f"pass policy_kwargs=dict(features_extractor_class={alternative}) with "
                f"sb3_epr.common.torch_layers.{alternative}."
            )
