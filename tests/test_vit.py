"""The ViT's two stems: the linear patch embedding and the pooled convolution."""

from __future__ import annotations

import pytest
import torch

from mvla_rl import MemoryVLAPolicy
from mvla_rl.encoders.vit import PatchViT
from tests.policy_utils import tiny_config, tiny_policy


def _cube_at(row: int, col: int, colour: tuple[float, float, float]) -> torch.Tensor:
    """A grey 32 px frame with a 2 x 2 px cube of ``colour`` whose top-left pixel is (row, col)."""
    image = torch.full((1, 3, 32, 32), 0.5)
    image[0, :, row : row + 2, col : col + 2] = torch.tensor(colour)[:, None, None]
    return image


def _patch_tokens(vit: PatchViT, image: torch.Tensor) -> torch.Tensor:
    """The stem's tokens [16, width] before the transformer (patch 8 on 32 px: a 4 x 4 grid)."""
    return vit.patch(image * 2.0 - 1.0).flatten(2)[0].T


def test_the_conv_stem_token_is_the_same_wherever_the_cube_sits_in_its_patch():
    torch.manual_seed(0)
    conv = PatchViT(32, 8, 16, 1, 2, stem="conv")
    linear = PatchViT(32, 8, 16, 1, 2, stem="patch")
    red, blue = (0.9, 0.1, 0.1), (0.1, 0.1, 0.9)
    a, b, c = _cube_at(9, 9, red), _cube_at(13, 12, red), _cube_at(9, 9, blue)  # all in patch (1, 1)
    with torch.no_grad():
        ta, tb, tc = (_patch_tokens(conv, x)[5] for x in (a, b, c))
        la, lb = (_patch_tokens(linear, x)[5] for x in (a, b))
    assert torch.allclose(ta, tb, atol=1e-6)  # the same colour anywhere in the patch: the same token
    assert (ta - tc).abs().max() > 1e-2  # another colour: another token
    assert (la - lb).abs().max() > 1e-2  # the linear embedding tells the two places apart
    with torch.no_grad():  # the other patches show only the table in all three frames
        assert torch.allclose(_patch_tokens(conv, a)[0], _patch_tokens(conv, c)[0], atol=1e-6)


def test_a_policy_with_the_conv_stem_acts_and_round_trips(tmp_path):
    policy = tiny_policy(vision={"stem": "conv"})
    assert policy.config.vision.stem == "conv"
    images = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    p, c = policy.encoder([images], ["touch the red cube", "touch the blue cube"])
    assert p.shape == (2, 16, 16) and c.shape == (2, 32)
    policy.save_pretrained(tmp_path / "p")
    loaded = MemoryVLAPolicy.from_pretrained(tmp_path / "p").eval()
    assert loaded.config.vision.stem == "conv"
    q, d = loaded.encoder([images], ["touch the red cube", "touch the blue cube"])
    assert torch.equal(p, q) and torch.equal(c, d)


def test_an_unknown_stem_is_a_clear_error():
    with pytest.raises(TypeError, match="vision.stem='pixel' must be one of 'patch', 'conv'"):
        MemoryVLAPolicy(tiny_config(vision={"stem": "pixel"}))


def test_instruction_film_starts_as_the_plain_tokens_and_then_reads_the_instruction():
    images = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    same = ["touch the red cube", "touch the red cube"]
    torch.manual_seed(0)
    plain = MemoryVLAPolicy(tiny_config()).eval()
    torch.manual_seed(0)
    film = MemoryVLAPolicy(tiny_config(perception={"instruction_film": True})).eval()
    with torch.no_grad():
        torch.testing.assert_close(
            film.encoder([images], same)[0], plain.encoder([images], same)[0], rtol=0, atol=0
        )
        film.encoder.film.weight.normal_(std=0.1)  # as training moves it off zero
        p_red, c = film.encoder([images], same)
        p_blue, _ = film.encoder([images], ["touch the blue cube", "touch the blue cube"])
        q_red, _ = plain.encoder([images], same)
        q_blue, _ = plain.encoder([images], ["touch the blue cube", "touch the blue cube"])
    assert torch.equal(q_red, q_blue)  # the paper's perceptual tokens do not read the instruction
    assert (p_red - p_blue).abs().max() > 1e-3  # these do
    scale, shift = film.encoder.film(c).chunk(2, -1)
    torch.testing.assert_close(p_red, q_red * (1 + scale[:, None]) + shift[:, None])
    # a frame stack: each row's instruction conditions all of its frames
    stacked = MemoryVLAPolicy(tiny_config(perception={"instruction_film": True}, vision={"history": 2}))
    with torch.no_grad():
        stacked.encoder.film.weight.normal_(std=0.1)
        frames = torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
        p, c = stacked.encoder([frames], ["touch the red cube", "touch the blue cube"], frames=2)
    assert p.shape == (4, 16, 16) and c.shape == (2, 32)


def test_vision_instruction_film_conditions_the_towers_on_the_instructions_words():
    images = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    red, blue = ["touch the red cube"] * 2, ["touch the blue cube"] * 2
    for stem in ("patch", "conv"):
        torch.manual_seed(0)
        plain = MemoryVLAPolicy(tiny_config(vision={"stem": stem})).eval()
        torch.manual_seed(0)
        film = MemoryVLAPolicy(tiny_config(vision={"stem": stem, "instruction_film": True})).eval()
        film.load_state_dict(plain.state_dict(), strict=False)  # the same towers; the FiLM at zero
        with torch.no_grad():
            torch.testing.assert_close(
                film.encoder([images], red), plain.encoder([images], red), rtol=0, atol=0
            )
            for layer in film.encoder.tower_films:
                layer.weight.normal_(std=0.5)  # as training moves it off zero
            p_red, _ = film.encoder([images], red)
            p_blue, _ = film.encoder([images], blue)
            p_again, _ = film.encoder([images], ["Touch the red cube."] * 2)  # case and punctuation ignored
        assert (p_red - p_blue).abs().max() > 1e-3
        torch.testing.assert_close(p_again, p_red, rtol=0, atol=0)
    # a frame stack encodes each distinct (frame, instruction) once, exactly as frame by frame:
    # two rows share their frames but not their instructions
    stacked = MemoryVLAPolicy(tiny_config(vision={"instruction_film": True, "history": 2})).eval()
    with torch.no_grad():
        for layer in stacked.encoder.tower_films:
            layer.weight.normal_(std=0.5)
        frames = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8).repeat(2, 1, 1, 1)
        p, _ = stacked.encoder([frames], ["touch the red cube", "touch the blue cube"], frames=2)
        one = [
            stacked.encoder([frames[i : i + 1]], [t])[0]
            for i, t in enumerate(["touch the red cube"] * 2 + ["touch the blue cube"] * 2)
        ]
    torch.testing.assert_close(p, torch.cat(one), rtol=1e-5, atol=1e-6)
    assert (p[0] - p[2]).abs().max() > 1e-3  # the same frame under two instructions


def test_vision_instruction_film_refuses_pretrained_towers():
    with pytest.raises(ValueError, match="vision.instruction_film conditions the from-scratch towers"):
        tiny_config(vision={"instruction_film": True, "dino_path": "/some/dino"})
