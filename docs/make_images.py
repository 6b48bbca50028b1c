"""Reproduce the README's pictures: one frame of the default flame and a contact sheet of
every built-in preset, composited over black.  Run: python docs/make_images.py"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image, ImageDraw

HERE = Path(__file__).parent
SIZE = (192, 288)


def render(preset: str, out: Path) -> Image.Image:
    subprocess.run([sys.executable, "-m", "flamecli", "render", "--preset", preset, "--steps", "1", "--out", str(out),
                    "--size", f"{SIZE[0]}x{SIZE[1]}", "--renderer", "raymarch", "--quiet", "--camera", "distance=14,elevation=5,fov=30"],
                   check=True)
    frame = Image.open(out / "frame_00000.png")
    black = Image.new("RGBA", frame.size, (0, 0, 0, 255))
    black.alpha_composite(frame)
    return black.convert("RGB")


def main() -> None:
    presets = json.loads(subprocess.run([sys.executable, "-m", "flamecli", "presets", "--json"], check=True,
                                        capture_output=True, text=True).stdout)["presets"]
    with tempfile.TemporaryDirectory() as tmp:
        tiles = [(p["name"], render(p["key"], Path(tmp) / p["key"])) for p in presets]
    tiles[[n for n, _ in tiles].index("default")][1].save(HERE / "default.png")
    cols = 4
    rows = (len(tiles) + cols - 1) // cols
    sheet = Image.new("RGB", (cols * SIZE[0], rows * (SIZE[1] + 18)), (0, 0, 0))
    draw = ImageDraw.Draw(sheet)
    for i, (name, tile) in enumerate(tiles):
        x, y = (i % cols) * SIZE[0], (i // cols) * (SIZE[1] + 18)
        sheet.paste(tile, (x, y))
        draw.text((x + 4, y + SIZE[1] + 3), name, fill=(230, 230, 230))
    sheet.save(HERE / "presets.png")


if __name__ == "__main__":
    main()
