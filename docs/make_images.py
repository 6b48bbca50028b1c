"""Reproduce the README's pictures: a contact sheet (one frame of every built-in preset) and
strips of frames over one second for a calm and a turbulent preset, composited over black.

    python docs/make_images.py                 # renders every preset (standard set-up, seed 3)
    python docs/make_images.py --from DIR      # reuses the frames of `flame bench look --out DIR`

The standard measuring set-up of the look meter: 4 s at 30 fps, 192x288, the ray marcher.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image, ImageDraw

HERE = Path(__file__).parent
OUT = HERE / "images"
STRIPS = ("candle", "tall thin turbulent")
#: the contact sheet shows this frame of each sequence (2 s into the 4 s)
SHEET_FRAME = 60


def slug(label: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in label).strip("_")


def render(preset: str, out: Path) -> None:
    subprocess.run([sys.executable, "-m", "flamecli", "render", "--preset", preset, "--duration", "4", "--fps", "30",
                    "--size", "192x288", "--renderer", "raymarch", "--seed", "3", "--out", str(out), "--quiet"],
                   check=True, stdout=subprocess.DEVNULL)


def over_black(path: Path) -> Image.Image:
    frame = Image.open(path).convert("RGBA")
    black = Image.new("RGBA", frame.size, (0, 0, 0, 255))
    black.alpha_composite(frame)
    return black.convert("RGB")


def labelled_row(tiles: list[Image.Image], labels: list[str]) -> Image.Image:
    w, h = tiles[0].size
    row = Image.new("RGB", (len(tiles) * w, h + 18), (0, 0, 0))
    draw = ImageDraw.Draw(row)
    for i, (tile, label) in enumerate(zip(tiles, labels)):
        row.paste(tile, (i * w, 0))
        draw.text((i * w + 4, h + 3), label, fill=(230, 230, 230))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="source", default=None, help="folder of `flame bench look --out DIR`")
    args = ap.parse_args()
    presets = json.loads(subprocess.run([sys.executable, "-m", "flamecli", "presets", "--json"], check=True,
                                        capture_output=True, text=True).stdout)["presets"]
    names = [p["name"] for p in presets]
    OUT.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.source) if args.source else Path(tmp)
        if not args.source:
            for name in names:
                render(name, base / slug(name))
        tiles = [over_black(base / slug(n) / f"frame_{SHEET_FRAME:05d}.png") for n in names]
        cols = 4
        rows = [labelled_row(tiles[i:i + cols], names[i:i + cols]) for i in range(0, len(tiles), cols)]
        sheet = Image.new("RGB", (cols * tiles[0].width, sum(r.height for r in rows)), (0, 0, 0))
        y = 0
        for r in rows:
            sheet.paste(r, (0, y))
            y += r.height
        sheet.save(OUT / "presets.png")
        for name in STRIPS:
            frames = [over_black(base / slug(name) / f"frame_{k:05d}.png") for k in range(30, 60, 3)]
            strip = labelled_row(frames, [f"{(k - 30) / 30:.1f} s" for k in range(30, 60, 3)])
            strip.save(OUT / f"strip_{slug(name)}.png")


if __name__ == "__main__":
    main()
