#!/usr/bin/env python3
"""Generate the media of the story "Pip Learns to Fly" (stories/pip-learns-to-fly/).

For each story part: a 12-second WebM clip (VP8 video, Opus audio) and a still PNG that is,
pixel for pixel, the decoded first frame of that clip; plus a 15-second theme clip with a
melody. Then it checks every clip with PyAV (decodes, duration, audio stream, no flashing) and
writes the measured durations into the story files (`clip_duration_s`, `theme_duration_s`).

Dev-only dependencies: Pillow, numpy (both in the project) and PyAV (`.venv/bin/pip install av`).
The runtime only uses the committed media files, never this script.

    .venv/bin/python scripts/make_story_media.py            # regenerate everything
    .venv/bin/python scripts/make_story_media.py --only p06-counting theme
    .venv/bin/python scripts/make_story_media.py --check    # only verify the committed media

Design rules for the pictures and sounds (the children are sensitive to sensory input):
calm pastel colours with low contrast, no flashing and no sudden full-screen changes, slow
movements, each character with its own colour and sound, soft sine-like tones with gentle
attacks, fades at the start and end of every clip so that looping or cutting never clicks.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import NamedTuple

import numpy as np
from PIL import Image, ImageDraw

REPO = Path(__file__).resolve().parent.parent
DEFAULT_STORY = REPO / "stories" / "pip-learns-to-fly"

W, H = 320, 180            # output size; small on purpose (the screens scale it up smoothly)
SS = 3                     # supersampling factor: draw at 3x, then average down (anti-aliasing)
FPS = 12
CLIP_S = 12.0
THEME_S = 15.0
SR = 48_000                # Opus works at 48 kHz
VIDEO_BITRATE = 220_000    # upper bound for libvpx constrained quality; flat shapes need little
AUDIO_BITRATE = 32_000     # mono Opus: transparent for soft tones
DURATION_TOLERANCE_S = 0.1
MAX_FLASH_AREA = 0.25      # max share of the picture changing by >= 10 % luminance in one frame

RGB = tuple[int, int, int]
Point = tuple[float, float]

# --- palette: soft pastels, nothing saturated, no pure black or white ----------------------
SKY_TOP: RGB = (186, 216, 232)
SKY_BOTTOM: RGB = (224, 238, 240)
SUNSET_TOP: RGB = (204, 200, 226)
SUNSET_BOTTOM: RGB = (244, 222, 204)
SUN: RGB = (250, 234, 180)
CLOUD: RGB = (242, 245, 246)
HILL_BACK: RGB = (198, 222, 176)
HILL_FRONT: RGB = (190, 216, 166)
GRASS: RGB = (178, 210, 156)
GRASS_BLADE: RGB = (150, 190, 130)
FLOWERS: tuple[RGB, ...] = ((236, 196, 204), (214, 200, 232), (246, 236, 200))
TRUNK: RGB = (160, 128, 100)
LEAVES: RGB = (140, 184, 128)
LEAVES_FRONT: RGB = (150, 192, 136)
BUSH: RGB = (146, 190, 132)
ROCK: RGB = (196, 194, 186)
EYE: RGB = (80, 72, 68)
PINK: RGB = (238, 186, 182)
PIP_BODY: RGB = (244, 214, 118)
PIP_WING: RGB = (232, 194, 96)
PIP_BEAK: RGB = (232, 170, 104)
ROSA_BODY: RGB = (242, 238, 232)
ROSA_EAR: RGB = (236, 198, 204)
BRUNO_BODY: RGB = (170, 134, 104)
BRUNO_LIGHT: RGB = (214, 186, 154)
BRUNO_NOSE: RGB = (110, 86, 72)
TULA_SHELL: RGB = (138, 176, 126)
TULA_PATTERN: RGB = (166, 198, 148)
TULA_SKIN: RGB = (190, 210, 152)
HONEY: RGB = (236, 196, 120)
POT: RGB = (214, 170, 130)
NOTE_COLOURS: tuple[RGB, ...] = ((208, 176, 214), (170, 196, 226), (232, 186, 170))
DOT: RGB = (248, 226, 150)
WIND: RGB = (236, 244, 248)
BUTTERFLY: RGB = (214, 192, 232)
RAINBOW: tuple[RGB, ...] = ((236, 204, 206), (240, 222, 196), (236, 234, 200),
                            (206, 228, 200), (198, 216, 236), (216, 206, 232))
FLOWER_SPOTS: tuple[tuple[float, float, int], ...] = (
    (18, 168, 0), (47, 176, 1), (88, 171, 2), (131, 177, 0), (152, 166, 1), (203, 174, 2),
    (236, 169, 0), (262, 177, 1), (300, 171, 2), (70, 139, 1), (246, 140, 0), (311, 146, 2),
)


# ============================================================================================
# Drawing
# ============================================================================================

def shade(colour: RGB, k: float) -> RGB:
    return (int(colour[0] * k), int(colour[1] * k), int(colour[2] * k))


def mix(a: RGB, b: RGB, k: float) -> RGB:
    k = min(1.0, max(0.0, k))
    return (round(a[0] + (b[0] - a[0]) * k), round(a[1] + (b[1] - a[1]) * k),
            round(a[2] + (b[2] - a[2]) * k))


def clamp01(x: float) -> float:
    return min(1.0, max(0.0, x))


def ease(t0: float, t1: float, t: float) -> float:
    """0 before t0, 1 after t1, a smooth S-curve in between (no sudden starts or stops)."""
    u = clamp01((t - t0) / (t1 - t0))
    return u * u * (3 - 2 * u)


def lerp(a: float, b: float, k: float) -> float:
    return a + (b - a) * k


class Canvas:
    """A frame being drawn, in output pixel coordinates (floats), supersampled."""

    def __init__(self, top: RGB = SKY_TOP, bottom: RGB = SKY_BOTTOM) -> None:
        ramp = np.linspace(0.0, 1.0, H * SS)[:, None]
        rows = np.array(top)[None, :] * (1 - ramp) + np.array(bottom)[None, :] * ramp
        pixels = np.repeat(rows[:, None, :], W * SS, axis=1).round().astype(np.uint8)
        self.img = Image.fromarray(pixels, "RGB")
        self.draw = ImageDraw.Draw(self.img)

    def finish(self) -> Image.Image:
        return self.img.reduce(SS)

    def oval(self, x: float, y: float, rx: float, ry: float, fill: RGB, angle: float = 0.0,
             edge: bool = True) -> None:
        """An ellipse centred at (x, y), rotated by `angle` degrees, with a soft darker edge."""
        a = math.radians(angle)
        ca, sa = math.cos(a), math.sin(a)
        pts = []
        for i in range(48):
            th = 2 * math.pi * i / 48
            ex, ey = rx * math.cos(th), ry * math.sin(th)
            pts.append((x + ex * ca - ey * sa, y + ex * sa + ey * ca))
        self.poly(pts, fill, edge)

    def circle(self, x: float, y: float, r: float, fill: RGB, edge: bool = True) -> None:
        self.oval(x, y, r, r, fill, 0.0, edge)

    def poly(self, pts: Sequence[Point], fill: RGB, edge: bool = True) -> None:
        scaled = [(px * SS, py * SS) for px, py in pts]
        self.draw.polygon(scaled, fill=fill, outline=shade(fill, 0.84) if edge else None,
                          width=SS if edge else 0)

    def line(self, pts: Sequence[Point], fill: RGB, width: float) -> None:
        scaled = [(px * SS, py * SS) for px, py in pts]
        self.draw.line(scaled, fill=fill, width=max(1, round(width * SS)), joint="curve")

    def limb(self, a: Point, b: Point, width: float, fill: RGB) -> None:
        """A thick rounded stroke (an arm or a branch) with a soft edge."""
        self.line([a, b], shade(fill, 0.84), width + 0.8)
        self.circle(b[0], b[1], width / 2 + 0.4, shade(fill, 0.84), edge=False)
        self.line([a, b], fill, width)
        self.circle(a[0], a[1], width / 2, fill, edge=False)
        self.circle(b[0], b[1], width / 2, fill, edge=False)

    def half_oval(self, x: float, y: float, rx: float, ry: float, fill: RGB) -> None:
        """The top half of an ellipse whose centre line is y (a turtle shell, a hill)."""
        pts = [(x + rx * math.cos(math.pi * i / 32), y - ry * math.sin(math.pi * i / 32))
               for i in range(33)]
        self.poly(pts, fill)

    def arc_band(self, x: float, y: float, r: float, width: float, fill: RGB) -> None:
        box = [(x - r) * SS, (y - r) * SS, (x + r) * SS, (y + r) * SS]
        self.draw.arc(box, 180, 360, fill=fill, width=round(width * SS))


def smile(c: Canvas, x: float, y: float, w: float, colour: RGB = EYE) -> None:
    pts = [(x + w * math.cos(th), y + 0.6 * w * math.sin(th))
           for th in np.linspace(0.25 * math.pi, 0.75 * math.pi, 8)]
    c.line(pts, colour, 0.7)


# --- scenery --------------------------------------------------------------------------------

def meadow(c: Canvas, t: float, sun_y: float = 32.0, clouds: bool = True) -> None:
    c.circle(272, sun_y, 19, mix(SUN, SKY_TOP, 0.55), edge=False)   # a soft halo, no rays
    c.circle(272, sun_y, 14, SUN, edge=False)
    if clouds:
        cloud(c, 40 + 1.5 * t, 30)
        cloud(c, 170 + 1.0 * t, 46, 0.8)
    c.oval(80, 142, 150, 40, HILL_BACK, edge=False)
    c.oval(270, 146, 130, 36, HILL_FRONT, edge=False)
    c.poly([(0, 130), (W, 130), (W, H), (0, H)], GRASS, edge=False)
    for x, y, k in FLOWER_SPOTS:
        c.circle(x, y, 1.9, FLOWERS[k], edge=False)
        c.circle(x, y, 0.7, SUN, edge=False)


def cloud(c: Canvas, x: float, y: float, s: float = 1.0) -> None:
    for dx, dy, r in ((-12, 2, 8), (0, -3, 11), (13, 1, 9), (3, 4, 8)):
        c.circle(x + dx * s, y + dy * s, r * s, CLOUD, edge=False)


def tree(c: Canvas, x: float, base: float, h: float, sway: float = 0.0,
         branch: bool = False) -> tuple[float, float]:
    """A tall tree; returns the crown centre. `branch` adds a bare top branch (p11, p12)."""
    top = base - h
    c.poly([(x - 7, base), (x + 7, base), (x + 4, top + 10), (x - 4, top + 10)], TRUNK)
    if branch:
        c.limb((x - 2, top - 2), (x - 30 + sway, top - 20), 3.2, TRUNK)
    for dx, dy, r in ((-20, 12, 19), (20, 10, 20), (0, -6, 24), (-8, 20, 18), (12, 22, 17)):
        c.circle(x + dx + sway * (1 - dy / 30), top + dy, r, LEAVES)
    return x, top


def leaf_cover(c: Canvas, x: float, y: float, sway: float = 0.0) -> None:
    """A front cluster of leaves, drawn over a hiding Pip."""
    c.circle(x + sway, y, 13, LEAVES_FRONT)
    c.circle(x - 9 + sway, y + 5, 9, LEAVES_FRONT)


def bush(c: Canvas, x: float, y: float, s: float = 1.0) -> None:
    for dx, dy, r in ((-20, -6, 13), (20, -6, 13), (0, -14, 17), (-10, 0, 12), (10, 0, 12)):
        c.circle(x + dx * s, y + dy * s, r * s, BUSH)


def tall_grass(c: Canvas, x: float, y: float, t: float, width: float = 44) -> None:
    n = 14
    for i in range(n):
        bx = x - width / 2 + width * i / (n - 1)
        hgt = 26 + 6 * math.sin(i * 1.7)
        tip = bx + 3 * math.sin(2 * math.pi * t / 5 + i * 0.6)
        colour = GRASS_BLADE if i % 2 else shade(GRASS_BLADE, 1.06)
        c.poly([(bx - 2.6, y), (bx + 2.6, y), (tip, y - hgt)], colour, edge=False)


def rock(c: Canvas, x: float, y: float) -> None:
    c.half_oval(x, y, 27, 16, ROCK)


def honey_pot(c: Canvas, x: float, y: float, s: float = 1.0) -> None:
    c.oval(x, y - 9 * s, 10 * s, 9 * s, POT)
    c.oval(x, y - 17 * s, 8 * s, 2.5 * s, shade(POT, 0.92))
    c.oval(x, y - 18 * s, 6 * s, 1.6 * s, HONEY, edge=False)


def music_note(c: Canvas, x: float, y: float, s: float, colour: RGB) -> None:
    """A small music note; `s` in 0..1 makes it grow in and shrink away (no blinking)."""
    if s <= 0.03:
        return
    c.oval(x, y, 3.0 * s, 2.2 * s, colour, angle=-20)
    c.line([(x + 2.6 * s, y), (x + 2.6 * s, y - 10 * s)], shade(colour, 0.84), 1.1 * s)
    c.line([(x + 2.6 * s, y - 10 * s), (x + 6 * s, y - 7 * s)], shade(colour, 0.84), 1.1 * s)


def floating_notes(c: Canvas, t: float, starts: Sequence[float], x: float, y: float,
                   size: float = 1.6) -> None:
    """Notes that rise slowly from (x, y), one for each start time, each living 2.4 s."""
    for i, t0 in enumerate(starts):
        age = t - t0
        if 0 <= age <= 2.4:
            grow = ease(0, 0.5, age) * (1 - ease(1.8, 2.4, age))
            music_note(c, x + 6 * math.sin(age * 1.6 + i), y - 9 * age, size * grow,
                       NOTE_COLOURS[i % len(NOTE_COLOURS)])


def butterfly(c: Canvas, x: float, y: float, t: float, s: float = 1.0) -> None:
    open_ = 0.7 + 0.3 * math.sin(2 * math.pi * 0.8 * t)
    for side in (-1, 1):
        c.oval(x + side * 4 * open_ * s, y - 1.5 * s, 4 * open_ * s, 3.5 * s, BUTTERFLY,
               edge=False)
        c.oval(x + side * 3 * open_ * s, y + 2.5 * s, 3 * open_ * s, 2.5 * s,
               shade(BUTTERFLY, 0.95), edge=False)
    c.oval(x, y, 0.8 * s, 3.2 * s, shade(BUTTERFLY, 0.7), edge=False)


def wind_line(c: Canvas, x: float, y: float) -> None:
    pts = [(x + i * 4, y + 1.6 * math.sin(i * 0.8)) for i in range(8)]
    c.line(pts, WIND, 1.2)


# --- characters -----------------------------------------------------------------------------
# (x, y) is the point between the feet; f = +1 faces right, -1 faces left; s scales.

def draw_pip(c: Canvas, x: float, y: float, s: float = 1.0, f: int = 1, flap: float = 0.0,
             flying: bool = False) -> None:
    """Pip, the little yellow bird. flap in -1..1 moves the wing down..up."""
    def p(dx: float, dy: float) -> Point:
        return x + dx * s * f, y + dy * s

    if not flying:
        for dx in (-3, 2):
            c.line([p(dx, -2), p(dx, 0), p(dx + 2, 0)], PIP_BEAK, 1.0 * s)
    c.poly([p(-8, -11), p(-15, -15), p(-14, -8)], PIP_WING)                 # tail
    c.oval(*p(0, -10), 10 * s, 9 * s, PIP_BODY)
    c.oval(*p(1, -19.5), 1.8 * s, 3 * s, PIP_BODY, angle=15 * f)             # tuft
    c.poly([p(8.5, -13), p(14, -11.2), p(8.5, -9.4)], PIP_BEAK)             # beak
    c.circle(*p(4, -13), 1.5 * s, EYE, edge=False)
    c.circle(*p(5, -8.8), 1.6 * s, PINK, edge=False)
    reach = 6.5 if flying else 5.0
    phi = math.radians(150 + (55 if flying else 25) * flap)                # back-down .. back-up
    wx, wy = -1 + reach * math.cos(phi), -10 + reach * math.sin(phi)
    angle = math.degrees(phi) if f > 0 else 180 - math.degrees(phi)
    c.oval(*p(wx, wy), (7 if flying else 5.5) * s, 3.2 * s, PIP_WING, angle=angle)


def draw_rosa(c: Canvas, x: float, y: float, s: float = 1.0, f: int = 1,
              ears: float = 0.0) -> None:
    """Rosa, the white rabbit. ears in -1..1 tilts the ears back..forward."""
    def p(dx: float, dy: float) -> Point:
        return x + dx * s * f, y + dy * s

    c.circle(*p(-14, -13), 4.2 * s, ROSA_BODY)                                # tail
    c.oval(*p(-6, -2), 5.5 * s, 2.3 * s, ROSA_BODY)                           # back foot
    c.oval(*p(-2, -11), 12 * s, 10 * s, ROSA_BODY)
    c.oval(*p(6, -1.8), 4 * s, 2 * s, ROSA_BODY)                              # front foot
    for base_dx, tilt in ((6.0, -12.0), (10.5, 6.0)):
        phi = math.radians(270 + (tilt + 10 * ears) * f)
        cx, cy = p(base_dx, -30)
        ex, ey = cx + 9 * s * math.cos(phi), cy + 9 * s * math.sin(phi)
        c.oval(ex, ey, 9.5 * s, 3.2 * s, ROSA_BODY, angle=math.degrees(phi))
        c.oval(ex, ey, 7.0 * s, 1.5 * s, ROSA_EAR, angle=math.degrees(phi), edge=False)
    c.circle(*p(9, -24), 8 * s, ROSA_BODY)
    c.circle(*p(12, -25), 1.4 * s, EYE, edge=False)
    c.circle(*p(16.4, -22.6), 1.2 * s, ROSA_EAR, edge=False)
    c.circle(*p(11, -20.8), 1.5 * s, PINK, edge=False)


def draw_bruno(c: Canvas, x: float, y: float, s: float = 1.0, look: float = 0.0,
               cover: float = 0.0, wave: float = 0.0, t: float = 0.0) -> None:
    """Bruno, the big brown bear. look -1..1 turns his head; cover 0..1 puts his paws on his
    eyes; wave 0..1 raises his right paw to wave hello."""
    def p(dx: float, dy: float) -> Point:
        return x + dx * s, y + dy * s

    for dx in (-8, 8):
        c.oval(*p(dx, -5), 6.5 * s, 5 * s, BRUNO_BODY)
    c.oval(*p(0, -22), 17 * s, 19 * s, BRUNO_BODY)
    c.oval(*p(0, -19), 10.5 * s, 12 * s, BRUNO_LIGHT, edge=False)
    hx, hy = p(3 * look, -46)
    for side in (-1, 1):
        c.circle(hx + side * 10 * s, hy - 9.5 * s, 5 * s, BRUNO_BODY)
        c.circle(hx + side * 10 * s, hy - 9.5 * s, 2.6 * s, BRUNO_LIGHT, edge=False)
    c.circle(hx, hy, 13 * s, BRUNO_BODY)
    fx = hx + 4.5 * look * s
    for side in (-1, 1):
        c.circle(fx + side * 5 * s, hy - 3 * s, 1.6 * s, EYE, edge=False)
    c.oval(fx, hy + 4 * s, 6.5 * s, 4.8 * s, BRUNO_LIGHT)
    c.oval(fx, hy + 2 * s, 2.4 * s, 1.7 * s, BRUNO_NOSE, edge=False)
    smile(c, fx, hy + 3.6 * s, 2.6 * s)
    for side in (-1, 1):
        shoulder = p(side * 13, -32)
        rest = p(side * 18, -16)
        eye = (fx + side * 5 * s, hy - 3 * s)
        paw = (lerp(rest[0], eye[0], cover), lerp(rest[1], eye[1], cover))
        if side == 1 and wave > 0:
            swing = 4 * math.sin(2 * math.pi * t / 1.4)
            up = (x + (24 + swing) * s, y - 52 * s)
            paw = (lerp(paw[0], up[0], wave), lerp(paw[1], up[1], wave))
        c.limb(shoulder, paw, 7.5 * s, BRUNO_BODY)
        c.circle(paw[0], paw[1], 3.2 * s, BRUNO_LIGHT, edge=False)


def draw_tula(c: Canvas, x: float, y: float, s: float = 1.0, f: int = 1, head: float = 1.0,
              step: float = 0.0) -> None:
    """Tula, the little green turtle. head 0..1 is in the shell..out; step is the walk phase
    in cycles (0 = standing)."""
    def p(dx: float, dy: float) -> Point:
        return x + dx * s * f, y + dy * s

    lift_a = 1.6 * max(0.0, math.sin(2 * math.pi * step))
    lift_b = 1.6 * max(0.0, -math.sin(2 * math.pi * step))
    for dx, lift in ((-11, lift_a), (-5, lift_b), (6, lift_a), (12, lift_b)):
        c.oval(*p(dx, -2.8 - lift), 3.3 * s, 3 * s, TULA_SKIN)
    c.poly([p(-17, -6), p(-22, -4.5), p(-17, -3.5)], TULA_SKIN)               # tail
    hx = lerp(10, 21, head)
    c.oval(*p(hx - 4, -8), 5 * s, 3.2 * s, TULA_SKIN)                          # neck
    c.circle(*p(hx, -10), 5.4 * s, TULA_SKIN)
    c.circle(*p(hx + 2, -11.5), 1.2 * s, EYE, edge=False)
    c.circle(*p(hx + 1.8, -8.3), 1.2 * s, PINK, edge=False)
    c.half_oval(x, y - 6 * s, 17 * s, 14 * s, TULA_SHELL)
    c.oval(*p(0, -12), 6 * s, 4.4 * s, TULA_PATTERN, edge=False)
    for dx in (-10.5, 10.5):
        c.oval(*p(dx, -9), 3.8 * s, 2.8 * s, TULA_PATTERN, edge=False)
    c.oval(x, y - 6 * s, 18 * s, 2.4 * s, shade(TULA_SHELL, 0.9))


def hop(t: float, period: float, height: float, start: float = 0.0) -> float:
    """Height above the ground of a regular hop (0 on the ground)."""
    if t < start:
        return 0.0
    return height * abs(math.sin(math.pi * (t - start) / period))


# ============================================================================================
# Scenes: draw(canvas, t) for t in [0, duration)
# ============================================================================================

def scene_p01(c: Canvas, t: float) -> None:
    """Pip on the grass: small hops, slow wing flutters, singing."""
    meadow(c, t)
    lift = sum(hop(t, 0.5, 7, t0) if t0 <= t < t0 + 0.5 else 0.0 for t0 in (2.0, 5.0, 8.0))
    flap = 0.5 * math.sin(2 * math.pi * t / 2.5)
    draw_pip(c, 150, 162 - lift, 3.2, 1, flap)
    floating_notes(c, t, (0.8, 3.4, 6.1, 9.2), 200, 112, 2.0)


def scene_p02(c: Canvas, t: float) -> None:
    """Rosa hops in a slow loop across the meadow."""
    meadow(c, t)
    x = 160 + 85 * math.sin(2 * math.pi * t / CLIP_S)
    facing = 1 if math.cos(2 * math.pi * t / CLIP_S) >= 0 else -1
    lift = hop(t, 1.0, 8)
    draw_rosa(c, x, 162 - lift, 2.3, facing, ears=math.sin(2 * math.pi * t) * 0.7)


def scene_p03(c: Canvas, t: float) -> None:
    """Bruno sways slowly (30 times a minute, like the robot) and waves hello twice."""
    meadow(c, t)
    honey_pot(c, 236, 172, 1.7)
    sway = 2.0 * math.sin(2 * math.pi * t / 2.0)
    wave = ease(1.5, 2.5, t) * (1 - ease(4.5, 5.5, t)) + ease(8, 9, t) * (1 - ease(10.6, 11.6, t))
    draw_bruno(c, 150 + sway, 174, 1.9, look=0.3 * math.sin(2 * math.pi * t / 6), wave=wave, t=t)


def tula_walk(t: float) -> tuple[float, float, float]:
    """Tula's x, head and walk phase in p04: walks, hides from a butterfly, peeks, walks on."""
    x = 84 + 15 * min(t, 6.0) + 15 * max(0.0, t - 10.2)
    head = 1 - ease(6.2, 7.0, t) + ease(8.8, 9.8, t)
    step = t / 1.5 if (t < 6.0 or t > 10.2) else 4.0
    return x, head, step


def scene_p04(c: Canvas, t: float) -> None:
    """Tula walks slowly; a butterfly comes by, she hides in her shell, then peeks out."""
    meadow(c, t)
    x, head, step = tula_walk(t)
    draw_tula(c, x, 164, 2.4, 1, head, step)
    if 3.5 <= t <= 11.5:
        u = (t - 3.5) / 8.0
        butterfly(c, lerp(335, -15, u), 96 + 14 * math.sin(2 * math.pi * u * 1.5), t, 3.5)


def friends_row(c: Canvas, t: float) -> None:
    bob = [1.2 * math.sin(2 * math.pi * t / 2 + k) for k in range(4)]
    rosa_lift = hop(t, 0.6, 7, 2.6) if 2.6 <= t < 3.8 else 0.0
    raise_paw = ease(5.6, 6.4, t) * (1 - ease(8.0, 8.8, t))
    draw_pip(c, 66, 164 + bob[0], 1.7, 1, 0.3 * math.sin(2 * math.pi * t / 3))
    draw_rosa(c, 116, 164 + bob[1] - rosa_lift, 1.45, 1)
    draw_bruno(c, 192, 170 + bob[2] * 0.5, 1.3, look=-0.4, wave=raise_paw, t=t)
    draw_tula(c, 262, 166 + bob[3] * 0.3, 1.45, -1)


def scene_p05(c: Canvas, t: float) -> None:
    """The four friends together on a sunny morning; the sun climbs a little."""
    meadow(c, t, sun_y=40 - 8 * ease(0, CLIP_S, t))
    friends_row(c, t)


HIDE_LAYOUT = {"rock": 46.0, "bush": 168.0, "grass": 234.0, "tree": 288.0}
HIDER = 1.1      # size of Rosa, Tula and Pip in the hide-and-seek scenes
SEEKER = 1.15    # size of Bruno in the hide-and-seek scenes


def hiding_place(c: Canvas, t: float) -> None:
    meadow(c, t)
    tree(c, HIDE_LAYOUT["tree"], 166, 100)
    rock(c, HIDE_LAYOUT["rock"], 170)


def counting_bruno(c: Canvas, t: float) -> None:
    draw_bruno(c, HIDE_LAYOUT["rock"] + 2, 160 + 0.8 * math.sin(2 * math.pi * t / 2), SEEKER,
               cover=1.0)


def scene_p06(c: Canvas, t: float) -> None:
    """Bruno on the rock, paws on his eyes, counting: one soft dot appears per count."""
    hiding_place(c, t)
    bush(c, HIDE_LAYOUT["bush"], 168, 1.25)
    counting_bruno(c, t)
    for i, t0 in enumerate((1.5, 3.5, 5.5, 7.5, 9.5)):
        r = 5.0 * ease(t0, t0 + 0.6, t)
        if r > 0.1:
            c.circle(22 + 13 * i, 60 - 7 * math.sin(math.pi * i / 4), r, DOT)
    tip = 1.2 * math.sin(2 * math.pi * t / 1.5)
    draw_rosa(c, 118, 166 - abs(tip), HIDER, 1)
    draw_tula(c, 206, 168, HIDER, 1, 1.0)
    draw_pip(c, 244, 166 - abs(tip) * 0.7, HIDER, 1)
    tall_grass(c, HIDE_LAYOUT["grass"] + 24, 172, t, 24)


def rosa_hiding_x(t: float) -> float:
    return lerp(112, HIDE_LAYOUT["bush"] + 4, ease(0.5, 3.5, t))


def tula_hiding_x(t: float) -> float:
    return lerp(190, HIDE_LAYOUT["grass"] - 4, ease(2.0, 8.0, t))


PIP_CLIMB: tuple[tuple[float, float, float], ...] = (
    # time, x, y: Pip's hops from the ground up into the leaves of the tall tree
    (0.0, 250.0, 166.0), (6.0, 262.0, 150.0), (7.2, 272.0, 128.0), (8.4, 268.0, 104.0),
    (9.6, 282.0, 84.0), (10.8, 290.0, 78.0),
)


def pip_climb(t: float) -> tuple[float, float]:
    for (t0, x0, y0), (t1, x1, y1) in zip(PIP_CLIMB, PIP_CLIMB[1:]):
        if t < t1:
            k = ease(t0 + (t1 - t0) * 0.4, t1, t) if t0 > 0 else ease(t1 - 0.8, t1, t)
            return lerp(x0, x1, k), lerp(y0, y1, k) - 6 * math.sin(math.pi * k)
    return PIP_CLIMB[-1][1], PIP_CLIMB[-1][2]


def scene_p07(c: Canvas, t: float) -> None:
    """The friends hide: Rosa behind the bush, Tula in the tall grass, Pip up the tree."""
    hiding_place(c, t)
    counting_bruno(c, t)
    rx = rosa_hiding_x(t)
    draw_rosa(c, rx, 166 - hop(t, 0.75, 5, 0.5) * (1 - ease(3.3, 3.5, t)), HIDER, 1)
    bush(c, HIDE_LAYOUT["bush"], 168, 1.25)
    walking = 2.0 < t < 8.0
    draw_tula(c, tula_hiding_x(t), 170, HIDER, 1, 1.0, t / 1.5 if walking else 0.0)
    tall_grass(c, HIDE_LAYOUT["grass"], 172, t)
    px, py = pip_climb(t)
    draw_pip(c, px, py, HIDER, 1, 0.3 * math.sin(2 * math.pi * t / 1.2) if t > 5.5 else 0.0)
    if t > 10.4:
        leaf_cover(c, HIDE_LAYOUT["tree"] + 2, 84)


def hidden_friends(c: Canvas, t: float, rosa_up: float = 0.0, tula_out: float = 0.0) -> None:
    """Rosa's ear tips above the bush, Tula in the grass, Pip hidden in the tree's leaves."""
    wiggle = 0.6 * math.sin(2 * math.pi * t / 2.2)
    draw_rosa(c, HIDE_LAYOUT["bush"] + 4, 166 - 20 * rosa_up - hop(t, 0.8, 4, 4.0) * rosa_up,
              HIDER, -1 if rosa_up > 0.5 else 1, ears=wiggle)
    bush(c, HIDE_LAYOUT["bush"], 168, 1.25)
    tx = lerp(HIDE_LAYOUT["grass"] - 4, HIDE_LAYOUT["grass"] - 30, tula_out)
    draw_tula(c, tx, 170, HIDER, -1 if tula_out > 0 else 1, 0.4 + 0.6 * tula_out,
              (t / 1.5) if 0 < tula_out < 1 else 0.0)
    if tula_out < 1:
        tall_grass(c, HIDE_LAYOUT["grass"], 172, t)
    else:
        tall_grass(c, HIDE_LAYOUT["grass"] + 14, 172, t, 20)
    draw_pip(c, 290, 78, HIDER, 1)
    leaf_cover(c, HIDE_LAYOUT["tree"] + 2, 84)


def scene_p08(c: Canvas, t: float) -> None:
    """Bruno opens his eyes and looks this way and that way."""
    hiding_place(c, t)
    cover = 1 - ease(0.2, 1.2, t)
    look = math.sin(2 * math.pi * max(0.0, t - 1.2) / 6.0)
    draw_bruno(c, 90, 170, SEEKER, look=look, cover=cover)
    hidden_friends(c, t)


def scene_p09(c: Canvas, t: float) -> None:
    """Bruno finds Rosa (she pops up from the bush), then Tula (she walks out of the grass)."""
    hiding_place(c, t)
    bx = lerp(90, 116, ease(0.0, 2.0, t))
    look = lerp(0.6, -0.2, ease(4.5, 5.5, t)) if t < 9 else 0.8 * math.sin(
        2 * math.pi * (t - 9) / 3)
    draw_bruno(c, bx, 170, SEEKER, look=look)
    hidden_friends(c, t, rosa_up=ease(2.0, 3.2, t), tula_out=ease(6.0, 8.5, t))


def scene_p10(c: Canvas, t: float) -> None:
    """Rosa and Bruno, with Tula on his back, run across the meadow to the tall tree."""
    meadow(c, t)
    tree(c, 288, 166, 100)
    draw_pip(c, 290, 76, 0.9, 1)
    leaf_cover(c, 290, 82)
    going = 1 - ease(9.5, 11.0, t)
    run = ease(0.0, 1.0, t)
    rosa_x = 70 + 150 * ease(0.2, 10.5, t)
    bruno_x = 26 + 150 * ease(0.0, 10.8, t)
    stride = abs(math.sin(2 * math.pi * 1.25 * t)) * going * run
    s = 1.15
    by = 170 - 2.0 * stride
    draw_tula(c, bruno_x + 10 * s, by - 47 * s, 0.95, 1, 1.0)      # riding on his back
    draw_bruno(c, bruno_x, by, s, look=0.6, wave=0.0)
    draw_rosa(c, rosa_x, 170 - 6 * stride, 1.15, 1, ears=-0.8 * going)


BRANCH_TIP = (198.0, 47.0)   # where Pip stands in p11 and takes off in p12 (tree at x=228)


def scene_p11(c: Canvas, t: float) -> None:
    """Pip high on the top branch in a soft wind; his friends look up and encourage him."""
    meadow(c, t, clouds=False)
    sway = 2.0 * math.sin(2 * math.pi * t / 4.0)
    for i in range(3):
        wx = (t * 14 + i * 110) % 380 - 40
        wind_line(c, wx, 40 + 30 * i)
    tree(c, 228, 172, 104, sway, branch=True)
    flutter = 0.5 * math.sin(2 * math.pi * t / 1.0) * ease(7.5, 8.5, t)
    draw_pip(c, BRANCH_TIP[0] + sway, BRANCH_TIP[1], 1.1, -1, flutter)
    cheer = hop(t, 0.7, 3, 8.0) if t > 8.0 else 0.0
    draw_rosa(c, 56, 168 - cheer, 1.2, 1, ears=-0.5)
    draw_bruno(c, 128, 172 - cheer * 0.5, 1.2, look=0.8, wave=ease(8.0, 9.0, t), t=t)
    draw_tula(c, 170, 172, 0.95, 1, 1.0)


def pip_flight(t: float) -> tuple[float, float, bool]:
    """Pip's path in p12: flaps on the branch, flies up over the meadow, glides down, lands."""
    start = BRANCH_TIP
    if t < 1.2:
        return start[0], start[1], False
    if t < 5.0:
        k = ease(1.2, 5.0, t)
        return lerp(start[0], 150, k), lerp(start[1], 26, k) - 8 * math.sin(math.pi * k), True
    if t < 9.4:
        k = ease(5.0, 9.4, t)
        return lerp(150, 94, k), lerp(26, 168, k * k), True
    return 94, 168 - hop(t, 0.6, 5, 10.0) * (1 - ease(11.2, 11.8, t)), False


def scene_p12(c: Canvas, t: float) -> None:
    """Pip flies! Over the meadow and down to his friends, while the sky turns to sunset."""
    k = ease(2.0, CLIP_S, t)
    c_sky = Canvas(mix(SKY_TOP, SUNSET_TOP, k), mix(SKY_BOTTOM, SUNSET_BOTTOM, k))
    c.img.paste(c_sky.img)
    meadow(c, t, sun_y=32 + 22 * k, clouds=False)
    tree(c, 228, 172, 104, branch=True)
    x, y, flying = pip_flight(t)
    facing = -1 if t < 9.4 else 1
    flap_rate = 1.5 if t < 5 else 0.8
    flap = math.sin(2 * math.pi * flap_rate * (t - 1.2)) if flying else 0.0
    happy = hop(t, 0.8, 3, 9.6) * (1 - ease(11.2, 11.8, t)) if t > 9.6 else 0.0
    draw_rosa(c, 56, 168 - happy, 1.2, 1, ears=0.4 * math.sin(2 * math.pi * t))
    draw_bruno(c, 128, 172, 1.2, look=lerp(0.8, -0.5, ease(5.0, 9.0, t)),
               wave=ease(9.6, 10.4, t) * (1 - ease(11.0, 11.8, t)), t=t)
    draw_tula(c, 170, 172, 0.95, 1, 1.0)
    draw_pip(c, x, y, 1.1, facing, flap, flying)


THEME_BPM = 128.0   # 32 beats = 15 s: 8 bars of 4/4


def scene_theme(c: Canvas, t: float) -> None:
    """The four friends in a row under a pastel rainbow, bouncing gently to the song."""
    beat = 60.0 / THEME_BPM
    meadow(c, t, clouds=False)
    for i, colour in enumerate(RAINBOW):
        c.arc_band(160, 150, 120 - 6 * i, 6.2, colour)
    meadow_front(c)
    bounce = [hop(t, 2 * beat, 4, k * beat) * (1 - ease(THEME_S - 1.0, THEME_S - 0.4, t))
              for k in range(4)]
    draw_pip(c, 58, 160 - bounce[0], 1.3, 1, 0.5 * math.sin(2 * math.pi * t / (4 * beat)))
    draw_rosa(c, 114, 160 - bounce[1], 1.1, 1, ears=0.6 * math.sin(2 * math.pi * t / (2 * beat)))
    draw_bruno(c, 186, 166 - bounce[2] * 0.6, 1.0, look=0.3 * math.sin(2 * math.pi * t / (8 * beat)),
               wave=ease(2.0, 3.0, t) * (1 - ease(THEME_S - 2.0, THEME_S - 1.0, t)), t=t)
    draw_tula(c, 262, 164 - bounce[3] * 0.4, 1.1, -1, 1.0)
    floating_notes(c, t, [k * 4 * beat + 0.3 for k in range(8)], 150, 70, 2.2)


def meadow_front(c: Canvas) -> None:
    """The grass again, in front of the rainbow's feet."""
    c.poly([(0, 132), (W, 132), (W, H), (0, H)], GRASS, edge=False)
    for x, y, k in FLOWER_SPOTS:
        if y > 132:
            c.circle(x, y, 1.9, FLOWERS[k], edge=False)
            c.circle(x, y, 0.7, SUN, edge=False)


# ============================================================================================
# Sound
# ============================================================================================

NOTE_RE = re.compile(r"^([A-G])([#b]?)(\d)$")
SEMITONES = {"C": 0, "D": 2, "E": 4, "F": 5, "G": 7, "A": 9, "B": 11}


def hz(note: str) -> float:
    """'A4' -> 440.0."""
    m = NOTE_RE.match(note)
    if not m:
        raise ValueError(f"bad note name {note!r}")
    semis = SEMITONES[m.group(1)] + {"#": 1, "b": -1, "": 0}[m.group(2)]
    midi = 12 * (int(m.group(3)) + 1) + semis
    return 440.0 * 2 ** ((midi - 69) / 12)


class Score:
    """A mono audio buffer that tones are added to."""

    def __init__(self, seconds: float) -> None:
        self.buf = np.zeros(round(seconds * SR), dtype=np.float64)

    def _add(self, t0: float, wave: np.ndarray) -> None:
        i0 = round(t0 * SR)
        n = min(len(wave), len(self.buf) - i0)
        if n > 0:
            self.buf[i0:i0 + n] += wave[:n]

    @staticmethod
    def _env(n: int, attack: float, decay: float, release: float = 0.03) -> np.ndarray:
        tt = np.arange(n) / SR
        env = np.minimum(1.0, tt / attack) * np.exp(-tt / decay)
        tail = min(n, round(release * SR))
        env[n - tail:] *= np.linspace(1.0, 0.0, tail)
        return env

    def note(self, t0: float, note: str | float, dur: float, amp: float = 0.25,
             decay: float = 0.5, attack: float = 0.012) -> None:
        """A soft, slightly bright tone (a sine with two quiet harmonics)."""
        f = hz(note) if isinstance(note, str) else note
        n = round(dur * SR)
        tt = np.arange(n) / SR
        wave = (np.sin(2 * np.pi * f * tt) + 0.18 * np.sin(4 * np.pi * f * tt)
                + 0.05 * np.sin(6 * np.pi * f * tt))
        self._add(t0, amp * self._env(n, attack, decay) * wave)

    def bell(self, t0: float, note: str, amp: float = 0.25) -> None:
        f = hz(note)
        n = round(2.0 * SR)
        tt = np.arange(n) / SR
        wave = (np.sin(2 * np.pi * f * tt) * np.exp(-tt / 0.8)
                + 0.22 * np.sin(2 * np.pi * 2.76 * f * tt) * np.exp(-tt / 0.25))
        self._add(t0, amp * self._env(n, 0.004, 10.0, 0.2) * wave)

    def glide(self, t0: float, f0: float, f1: float, dur: float, amp: float = 0.15) -> None:
        """A pitch slide with a rounded envelope: a chirp, a boing, a 'whoop'."""
        n = round(dur * SR)
        freq = np.linspace(f0, f1, n)
        phase = 2 * np.pi * np.cumsum(freq) / SR
        env = np.sin(np.pi * np.arange(n) / n) ** 2
        self._add(t0, amp * env * (np.sin(phase) + 0.1 * np.sin(2 * phase)))

    def wood(self, t0: float, f: float = 520.0, amp: float = 0.18) -> None:
        """A soft wooden 'tock' (Tula's steps)."""
        n = round(0.25 * SR)
        tt = np.arange(n) / SR
        wave = np.sin(2 * np.pi * f * tt) + 0.4 * np.sin(2 * np.pi * 1.5 * f * tt)
        self._add(t0, amp * self._env(n, 0.008, 0.06) * wave)

    def pad(self, t0: float, notes: Sequence[str], dur: float, amp: float = 0.05) -> None:
        """A quiet, sustained chord with slow fades (the warm background)."""
        n = round(dur * SR)
        tt = np.arange(n) / SR
        wave = sum(np.sin(2 * np.pi * hz(x) * tt) + 0.5 * np.sin(2 * np.pi * (hz(x) + 0.4) * tt)
                   for x in notes)
        fade = np.minimum(1.0, np.minimum(tt / 1.2, (dur - tt) / 1.2))
        self._add(t0, amp * fade * wave / len(notes))

    def wind(self, t0: float, dur: float, amp: float = 0.05, seed: int = 7) -> None:
        """Soft wind: low-passed noise that swells slowly."""
        from scipy.signal import butter, sosfilt

        n = round(dur * SR)
        noise = np.random.default_rng(seed).standard_normal(n)
        low = sosfilt(butter(2, 500, fs=SR, output="sos"), noise)
        tt = np.arange(n) / SR
        swell = 0.55 + 0.45 * np.sin(2 * np.pi * tt / 4.0 - np.pi / 2)
        fade = np.minimum(1.0, np.minimum(tt / 1.0, (dur - tt) / 1.0))
        self._add(t0, amp * swell * fade * low / (np.abs(low).max() + 1e-9))

    def melody(self, t0: float, notes: Sequence[tuple[str, float]], beat: float,
               amp: float = 0.22, decay: float = 0.45) -> float:
        """Notes as (name, beats); '-' is a rest. Returns the end time."""
        t = t0
        for name, beats in notes:
            if name != "-":
                self.note(t, name, beats * beat + 0.3, amp, decay)
            t += beats * beat
        return t

    def master(self) -> np.ndarray:
        """Fade in/out (so loops and cuts never click), even loudness, a safe peak."""
        out = self.buf.copy()
        n_in, n_out = round(0.12 * SR), round(0.6 * SR)
        out[:n_in] *= np.linspace(0.0, 1.0, n_in)
        out[-n_out:] *= np.linspace(1.0, 0.0, n_out) ** 2
        rms = float(np.sqrt(np.mean(out ** 2))) or 1.0
        gain = min(0.07 / rms, 0.35 / (float(np.abs(out).max()) or 1.0))  # ~ -23 dBFS RMS,
        return (out * gain).astype(np.float32)                              # peak <= -9 dBFS


def morning_pad(s: Score, seconds: float, amp: float = 0.04) -> None:
    s.pad(0.0, ("C4", "E4", "G4"), seconds / 2 + 0.6, amp)
    s.pad(seconds / 2 - 0.6, ("A3", "C4", "E4"), seconds / 2 + 0.6, amp)


def score_p01() -> Score:
    s = Score(CLIP_S)
    morning_pad(s, CLIP_S)
    for t0 in (0.8, 3.4, 6.1, 9.2):                       # Pip sings: tweet, tweet (, tweet)
        for k in range(3 if t0 > 6 else 2):
            s.glide(t0 + 0.22 * k, 1250, 1650, 0.11, 0.12)
    for t0 in (2.0, 5.0, 8.0):                            # hops
        s.glide(t0, 500, 700, 0.18, 0.10)
    s.melody(1.5, [("E5", 1), ("G5", 1), ("A5", 2), ("-", 2), ("G5", 1), ("E5", 1), ("D5", 2),
                   ("-", 2), ("E5", 1), ("G5", 1), ("C6", 2)], 0.42, 0.10)
    return s


def score_p02() -> Score:
    s = Score(CLIP_S)
    morning_pad(s, CLIP_S)
    scale = ("C5", "D5", "E5", "G5", "A5", "G5", "E5", "D5", "C5", "D5", "E5", "G5")
    for i in range(12):                                    # one soft boing per hop + a note
        s.glide(i + 0.05, 330, 520, 0.16, 0.10)
        s.note(i + 0.5, scale[i], 0.4, 0.12, 0.25)
    return s


def score_p03() -> Score:
    s = Score(CLIP_S)
    s.pad(0.0, ("F3", "A3", "C4"), 6.6, 0.05)
    s.pad(5.4, ("C3", "E3", "G3"), 6.6, 0.05)
    s.melody(0.5, [("C4", 2), ("E4", 2), ("G4", 2), ("E4", 2), ("F4", 2), ("A4", 2), ("G4", 4),
                   ("E4", 2), ("D4", 2), ("C4", 4)], 0.5, 0.2, 0.8)
    return s


def score_p04() -> Score:
    s = Score(CLIP_S)
    morning_pad(s, CLIP_S, 0.035)
    for t0 in (0.0, 1.5, 3.0, 4.5, 10.2):                 # step, by, step
        s.wood(t0 + 0.4, 520)
        s.wood(t0 + 1.15, 440)
    s.glide(6.2, 620, 380, 0.7, 0.10)                      # into the shell
    s.glide(8.8, 380, 700, 0.9, 0.10)                      # peeking out
    s.melody(3.6, [("A5", 0.5), ("G5", 0.5), ("E5", 1)], 0.4, 0.08)  # the butterfly
    return s


def score_p05() -> Score:
    s = Score(CLIP_S)
    morning_pad(s, CLIP_S)
    beat = 60.0 / 100
    s.melody(0.6, [("C5", 1), ("E5", 1), ("G5", 1), ("E5", 1), ("F5", 1), ("A5", 1), ("G5", 2),
                   ("E5", 1), ("G5", 1), ("C6", 1), ("G5", 1), ("A5", 1), ("G5", 1), ("E5", 2)],
             beat, 0.16)
    s.glide(2.6, 330, 520, 0.16, 0.09)                     # Rosa's little hop
    return s


def score_p06() -> Score:
    s = Score(CLIP_S)
    s.pad(0.0, ("C4", "E4", "G4"), CLIP_S, 0.03)
    for t0, name in zip((1.5, 3.5, 5.5, 7.5, 9.5), ("C5", "D5", "E5", "G5", "C6")):
        s.bell(t0, name, 0.22)                             # one, two, three, four, five
    return s


def score_p07() -> Score:
    s = Score(CLIP_S)
    s.pad(0.0, ("A3", "C4", "E4"), CLIP_S, 0.03)
    for i in range(14):                                    # tiptoe, tiptoe
        s.note(0.5 + 0.5 * i, ("E5", "C5")[i % 2], 0.2, 0.09, 0.08)
    for t0, name in zip((6.0, 7.2, 8.4, 9.6, 10.8), ("C5", "D5", "E5", "G5", "A5")):
        s.note(t0, name, 0.5, 0.14, 0.3)                   # Pip hops up, up, up
    return s


def score_p08() -> Score:
    s = Score(CLIP_S)
    s.pad(0.0, ("C4", "F4", "A4"), CLIP_S, 0.03)
    s.glide(0.3, 420, 640, 0.5, 0.08)                      # eyes open
    for t0, (a, b) in zip((1.8, 4.8, 7.8, 10.4), (("C5", "G5"), ("D5", "A5"),
                                                   ("C5", "G5"), ("D5", "A5"))):
        s.note(t0, a, 0.5, 0.14, 0.3)                      # "where are you?"
        s.note(t0 + 0.45, b, 0.8, 0.14, 0.4)
    return s


def score_p09() -> Score:
    s = Score(CLIP_S)
    morning_pad(s, CLIP_S, 0.035)
    for t0 in (2.2, 6.6):                                  # found you!
        s.melody(t0, [("C5", 1), ("E5", 1), ("G5", 1), ("C6", 2)], 0.16, 0.16, 0.3)
    s.note(9.4, "E5", 0.5, 0.12, 0.3)                      # but where is Pip?
    s.note(9.9, "D5", 0.5, 0.12, 0.3)
    s.note(10.4, "G5", 1.0, 0.12, 0.5)
    return s


def score_p10() -> Score:
    s = Score(CLIP_S)
    beat = 0.4
    run = ("C5", "D5", "E5", "G5", "A5", "G5", "E5", "D5")
    for i in range(26):                                    # run, run, run
        s.note(0.2 + beat * i, run[i % len(run)], 0.25, 0.10, 0.1)
    for i in range(13):
        s.note(0.2 + 2 * beat * i, ("C4", "G3")[i % 2], 0.4, 0.10, 0.2)
    s.melody(10.6, [("G5", 1), ("C6", 2)], 0.3, 0.12, 0.4)
    return s


def score_p11() -> Score:
    s = Score(CLIP_S)
    s.wind(0.0, CLIP_S, 0.07)
    s.pad(0.0, ("A3", "C4", "E4"), CLIP_S, 0.03)
    s.melody(1.0, [("A4", 1), ("C5", 1), ("E5", 2), ("-", 1), ("D5", 1), ("C5", 1), ("A4", 2)],
             0.55, 0.12, 0.6)
    s.melody(8.0, [("G4", 1), ("C5", 1), ("E5", 1), ("G5", 2)], 0.4, 0.14, 0.5)  # you can do it!
    return s


def score_p12() -> Score:
    s = Score(CLIP_S)
    s.pad(0.0, ("C4", "E4", "G4"), 6.6, 0.04)
    s.pad(5.4, ("F3", "A3", "C4"), 6.6, 0.04)
    for i in range(8):                                     # flap, flap, up, up
        s.glide(1.2 + 0.5 * i, 300 + 40 * i, 420 + 60 * i, 0.25, 0.06)
    s.melody(1.4, [("C5", 1), ("E5", 1), ("G5", 1), ("C6", 2), ("-", 1)], 0.5, 0.14)
    s.melody(5.0, [("A5", 1), ("G5", 1), ("E5", 1), ("D5", 1), ("E5", 1), ("C5", 2)], 0.55, 0.14)
    s.melody(9.6, [("G5", 1), ("E5", 1), ("C5", 1), ("E5", 1), ("G5", 2)], 0.35, 0.14, 0.5)
    return s


def score_theme() -> Score:
    """A simple cheerful tune in C major, 8 bars at 128 bpm (15 s), melody + bass + chords."""
    s = Score(THEME_S)
    beat = 60.0 / THEME_BPM
    melody = [
        ("C5", 1), ("E5", 1), ("G5", 1), ("E5", 1), ("F5", 1), ("A5", 1), ("G5", 2),
        ("E5", 1), ("G5", 1), ("C6", 1), ("G5", 1), ("A5", 1), ("G5", 1), ("E5", 2),
        ("D5", 1), ("E5", 1), ("F5", 1), ("D5", 1), ("E5", 1), ("G5", 1), ("C5", 2),
        ("D5", 1), ("E5", 1), ("F5", 1), ("B4", 1), ("C5", 3), ("-", 1),
    ]
    s.melody(0.0, melody, beat, 0.2, 0.35)
    chords = (("C3", "C4", "E4", "G4"), ("F3", "F4", "A4", "C5"), ("C3", "C4", "E4", "G4"),
              ("F3", "F4", "A4", "C5"), ("D3", "D4", "F4", "A4"), ("C3", "C4", "E4", "G4"),
              ("G3", "G4", "B4", "D5"), ("C3", "C4", "E4", "G4"))
    for bar, chord in enumerate(chords):
        t0 = bar * 4 * beat
        for k in (0, 2):
            s.note(t0 + k * beat, chord[0], 2 * beat, 0.12, 0.5)     # bass on beats 1 and 3
        for k in (1, 3):
            for name in chord[1:]:
                s.note(t0 + k * beat, name, beat, 0.035, 0.2)        # soft off-beat chords
    return s


# ============================================================================================
# Encoding and checking
# ============================================================================================

class Media(NamedTuple):
    draw: Callable[[Canvas, float], None]
    score: Callable[[], Score]
    seconds: float


MEDIA: dict[str, Media] = {
    "p01-pip": Media(scene_p01, score_p01, CLIP_S),
    "p02-rosa": Media(scene_p02, score_p02, CLIP_S),
    "p03-bruno": Media(scene_p03, score_p03, CLIP_S),
    "p04-tula": Media(scene_p04, score_p04, CLIP_S),
    "p05-meadow": Media(scene_p05, score_p05, CLIP_S),
    "p06-counting": Media(scene_p06, score_p06, CLIP_S),
    "p07-hiding": Media(scene_p07, score_p07, CLIP_S),
    "p08-looking": Media(scene_p08, score_p08, CLIP_S),
    "p09-found": Media(scene_p09, score_p09, CLIP_S),
    "p10-running": Media(scene_p10, score_p10, CLIP_S),
    "p11-treetop": Media(scene_p11, score_p11, CLIP_S),
    "p12-flying": Media(scene_p12, score_p12, CLIP_S),
    "theme": Media(scene_theme, score_theme, THEME_S),
}


def frames(media: Media) -> Iterator[Image.Image]:
    for i in range(round(media.seconds * FPS)):
        canvas = Canvas()
        media.draw(canvas, i / FPS)
        yield canvas.finish()


def encode(path: Path, media: Media) -> Image.Image:
    """Write the clip; return the first rendered frame (to measure the encoder's loss)."""
    import av

    audio = np.clip(media.score().master() * 32767, -32768, 32767).astype(np.int16)
    tmp = path.with_name(path.stem + ".part.webm")
    first: Image.Image | None = None
    # bitexact: no random segment id or library version in the file, so reruns are identical
    with av.open(str(tmp), "w", format="webm", container_options={"fflags": "+bitexact"}) as out:
        v = out.add_stream("libvpx", rate=FPS)
        v.width, v.height, v.pix_fmt = W, H, "yuv420p"
        v.bit_rate = VIDEO_BITRATE
        v.codec_context.gop_size = 4 * FPS
        v.codec_context.colorspace = 6            # BT.601 (SMPTE 170M), tagged so that
        v.codec_context.color_primaries = 6       # Chromium converts exactly as PyAV does
        v.codec_context.color_trc = 6
        v.codec_context.color_range = 1           # limited ("TV") range
        v.options = {"crf": "6", "qmin": "0", "qmax": "36", "deadline": "good",
                     "cpu-used": "0", "threads": "1", "auto-alt-ref": "1", "lag-in-frames": "16"}
        a = out.add_stream("libopus", rate=SR)
        a.layout = "mono"
        a.format = "s16"
        a.bit_rate = AUDIO_BITRATE
        chunk, sent = 960, 0
        for i, img in enumerate(frames(media)):
            first = first or img
            frame = av.VideoFrame.from_image(img).reformat(format="yuv420p")
            frame.pts = i
            out.mux(v.encode(frame))
            until = min(len(audio), round((i + 1) / FPS * SR))
            while sent < until:
                samples = audio[sent:sent + chunk]
                if len(samples) < chunk:
                    samples = np.pad(samples, (0, chunk - len(samples)))
                af = av.AudioFrame.from_ndarray(samples[None, :], format="s16", layout="mono")
                af.sample_rate, af.pts, af.time_base = SR, sent, Fraction(1, SR)
                out.mux(a.encode(af))
                sent += chunk
        out.mux(v.encode(None))
        out.mux(a.encode(None))
    tmp.replace(path)
    assert first is not None
    return first


@dataclass(frozen=True)
class ClipInfo:
    video_s: float
    container_s: float
    audio_s: float
    frames: int
    codecs: str
    first_frame: np.ndarray
    max_flash_area: float


def relative_luminance(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return lin @ np.array([0.2126, 0.7152, 0.0722])


def inspect(path: Path) -> ClipInfo:
    """Decode the whole clip with PyAV and measure it."""
    import av

    with av.open(str(path)) as inp:
        if not inp.streams.video or not inp.streams.audio:
            raise ValueError(f"{path.name}: needs one video and one audio stream")
        vs, aus = inp.streams.video[0], inp.streams.audio[0]
        codecs = f"{vs.codec_context.name} {vs.width}x{vs.height} + {aus.codec_context.name}"
        container_s = (inp.duration or 0) / 1e6
        rate = float(vs.average_rate or FPS)
        n, first, prev, flash = 0, None, None, 0.0
        for frame in inp.decode(vs):
            rgb = frame.to_ndarray(format="rgb24")
            lum = relative_luminance(rgb)
            if first is None:
                first = rgb
            if prev is not None:
                big = (np.abs(lum - prev) >= 0.1) & (np.minimum(lum, prev) < 0.8)
                flash = max(flash, float(big.mean()))
            prev, n = lum, n + 1
    with av.open(str(path)) as inp:
        samples = sum(f.samples for f in inp.decode(audio=0))
    if first is None:
        raise ValueError(f"{path.name}: no video frames")
    return ClipInfo(round(n / rate, 3), container_s, samples / SR, n, codecs, first, flash)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


# ============================================================================================
# The story files
# ============================================================================================

@dataclass(frozen=True)
class Target:
    key: str              # a part id, or "theme"
    clip: Path
    still: Path | None    # the theme has no still


def targets(story_dir: Path) -> list[Target]:
    story_file = story_dir / "story.toml"
    data = tomllib.loads(story_file.read_text(encoding="utf-8"))
    out = [Target("theme", story_dir / data["theme_clip"], None)]
    for part in data["parts"]:
        if part["id"] not in MEDIA:
            raise SystemExit(f"{story_file}: part {part['id']!r} has no scene in {__file__}")
        out.append(Target(part["id"], story_dir / part["clip"], story_dir / part["still"]))
    return out


def write_durations(story_dir: Path, durations: dict[str, float]) -> list[Path]:
    """Set clip_duration_s / theme_duration_s in every story*.toml of the folder (the
    translations share the media), keeping the hand-written comments and layout."""
    changed = []
    for path in sorted(story_dir.glob("story*.toml")):
        text = path.read_text(encoding="utf-8")
        lines, clip = text.splitlines(keepends=True), None
        for i, line in enumerate(lines):
            m = re.match(r'\s*(theme_clip|clip)\s*=\s*"([^"]+)"', line)
            if m:
                clip = m.group(2)
                continue
            m = re.match(r"(\s*(?:clip|theme)_duration_s\s*=\s*)([0-9.]+)(.*)", line, re.S)
            if m and clip in durations:
                lines[i] = f"{m.group(1)}{durations[clip]:.1f}{m.group(3)}"
        new = "".join(lines)
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed.append(path)
    return changed


def check(target: Target, expected_s: float) -> tuple[ClipInfo | None, list[str]]:
    import av

    try:
        info = inspect(target.clip)
    except (OSError, ValueError, av.FFmpegError) as exc:
        return None, [f"cannot read {target.clip.name}: {exc}"]
    problems = []
    for what, value in (("video", info.video_s), ("container", info.container_s),
                        ("audio", info.audio_s)):
        if abs(value - expected_s) > DURATION_TOLERANCE_S:
            problems.append(f"{what} lasts {value:.3f} s, expected {expected_s:.1f} s")
    if info.max_flash_area > MAX_FLASH_AREA:
        problems.append(f"flash risk: {info.max_flash_area:.0%} of the picture changes at once")
    if target.still is not None and not target.still.is_file():
        problems.append(f"still {target.still.name} is missing")
    elif target.still is not None:
        still = np.asarray(Image.open(target.still).convert("RGB"))
        if still.shape != info.first_frame.shape:
            problems.append(f"still is {still.shape}, first frame {info.first_frame.shape}")
        else:
            diff = int(np.abs(still.astype(int) - info.first_frame.astype(int)).max())
            if diff:
                problems.append(f"still differs from the clip's first frame (max {diff}/255)")
    return info, problems


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--story", type=Path, default=DEFAULT_STORY, help="story folder")
    ap.add_argument("--only", nargs="+", metavar="ID", help="part ids (or 'theme') to regenerate")
    ap.add_argument("--check", action="store_true", help="only verify the existing media")
    args = ap.parse_args(argv)
    story_dir: Path = args.story.resolve()
    todo = targets(story_dir)
    if args.only:
        unknown = set(args.only) - {t.key for t in todo}
        if unknown:
            ap.error(f"unknown ids: {', '.join(sorted(unknown))}")
    durations: dict[str, float] = {}
    failed = False
    for target in todo:
        if args.only and target.key not in args.only:
            continue
        media = MEDIA[target.key]
        if not args.check:
            target.clip.parent.mkdir(parents=True, exist_ok=True)
            rendered = encode(target.clip, media)
            first = inspect(target.clip).first_frame
            if target.still is not None:
                Image.fromarray(first).save(target.still, optimize=True)
            print(f"{target.key}: encoded, first frame PSNR {psnr(first, np.asarray(rendered)):.1f} dB")
        info, problems = check(target, media.seconds)
        if info is None:
            print(f"{target.key}: PROBLEMS: " + "; ".join(problems))
            failed = True
            continue
        durations[str(target.clip.relative_to(story_dir))] = info.video_s
        size = sum(p.stat().st_size for p in (target.clip, target.still) if p and p.is_file())
        print(f"{target.key}: {info.codecs}, {info.frames} frames, video {info.video_s:.2f} s, "
              f"container {info.container_s:.2f} s, audio {info.audio_s:.2f} s, "
              f"max change area {info.max_flash_area:.1%}, {size / 1024:.0f} KiB"
              + ("" if not problems else "  PROBLEMS: " + "; ".join(problems)))
        failed |= bool(problems)
    if not args.check:
        for path in write_durations(story_dir, durations):
            print(f"updated durations in {path.relative_to(REPO)}")
    total = sum(p.stat().st_size for p in (story_dir / "media").iterdir() if p.is_file())
    print(f"media total: {total / 1024 / 1024:.2f} MiB")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
