"""Vision-language-cognition: images + instruction -> perceptual tokens p, cognitive token c."""

from mvla_rl.encoders.vlc import VisionLanguageCognition

__all__ = ["VisionLanguageCognition"]
