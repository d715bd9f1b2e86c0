#!/usr/bin/env python3
"""Writes the layout files: validation/*.toml (beside it) and ../training/*.toml.

Every file is the 4v3 benchmark (boats, sensors, engagement, rewards) in
other waters, against the benchmark's opponents weighed equally (the five
rule tactics and the adaptive one, what `--opponent all` pools).

- validation/: six layouts written for the generalization benchmark and
  never trained on (tests/benches/generalization/run.sh);
- training/: twelve layouts of the same six kinds, each kind's geometry
  (where the land lies, how wide the water, where the threat comes from)
  drawn at random from another seed, for training on a randomized mix
  (README "Your own waters"); none repeats a validation layout.

Rerun after changing a layout: `python3 make.py`. The shapes are
drawn from fixed seeds, so the files are reproducible.
"""
import math
import random
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BASE = (ROOT / "4v3.toml").read_text().split("\n", 4)[4]
rng = random.Random(30)


def rough(points, depth, amp, closed=True):
    """Midpoint displacement: a coastline's detail on a coarse outline."""
    for _ in range(depth):
        out = []
        n = len(points)
        for i in range(n if closed else n - 1):
            a, b = points[i], points[(i + 1) % n]
            dx, dy = b[0] - a[0], b[1] - a[1]
            length = math.hypot(dx, dy)
            off = rng.uniform(-amp, amp) * length
            out.append(a)
            out.append(((a[0] + b[0]) / 2 - dy / length * off, (a[1] + b[1]) / 2 + dx / length * off))
        if not closed:
            out.append(points[-1])
        points = out
    return points


def blob(cx, cy, r, n=9, squash=1.0, rot=0.0):
    pts = [
        (cx + math.cos(rot + 2 * math.pi * i / n) * r * rng.uniform(0.75, 1.0),
         cy + math.sin(rot + 2 * math.pi * i / n) * r * rng.uniform(0.75, 1.0) * squash)
        for i in range(n)
    ]
    return rough(pts, 2, 0.08)


def fmt(points):
    return "[" + ", ".join(f"[{x:.1f}, {y:.1f}]" for x, y in points) + "]"


def write(name, about, route, islands, bearing=None, rocks=(), spawn=(2200.0, 3200.0), sector=70.0, where=None):
    layout = [f"[layout.Fixed]", f"route = {fmt(route)}"]
    if rocks:
        layout.append("rocks = [" + ", ".join(f"{{ center = [{x:.1f}, {y:.1f}], radius_m = {r:.1f} }}" for x, y, r in rocks) + "]")
    layout.append("")
    for label, pts in islands:
        layout += ["[[layout.Fixed.islands]]", f'name = "{label}"', f"points = {fmt(pts)}", ""]
    layout += [
        "# The benchmark's opponents, weighed equally (what --opponent all pools).",
        "[opponent.Mix]",
        "straight_charge = 1.0", "pack = 1.0", "circle_patrol = 1.0",
        "decoy_flank = 1.0", "evasive_charge = 1.0", "adaptive = 1.0", "",
    ]
    body = BASE.replace('name = "4v3"', f'name = "{name}"').replace('opponent = "RandomRule"\n', "")
    start, end = body.index("[layout.Procedural]"), body.index("[escort]")
    body = body[:start] + "\n".join(layout) + "\n" + body[end:]
    spawn_lines = (
        f"attacker_min_range_m = {spawn[0]:.1f}\nattacker_max_range_m = {spawn[1]:.1f}\n"
        f"attacker_sector_deg = {sector:.1f}\n"
    )
    if bearing:
        spawn_lines += f"attacker_bearing_deg = [{bearing[0]:.1f}, {bearing[1]:.1f}]\n"
    old = body[body.index("attacker_min_range_m"):body.index("escort_formation_m")]
    body = body.replace(old, spawn_lines)
    header = (
        f"# {'Validation' if where is None else 'Training'} layout `{name}`: {about}\n"
        + ("# Never trained on. Written by make.py beside this file; "
           if where is None else "# For training. Written by ../validation/make.py; ")
        + "the rest is the 4v3 benchmark.\n\n"
    )
    out = where or HERE
    out.mkdir(exist_ok=True)
    (out / f"{name}.toml").write_text(header + body)


c = 5000.0
# 1. A harbour channel 1.4 km wide between two coasts; the threat comes out
#    of the channel ahead.
north = rough([(0, 5700), (2500, 5800), (5000, 5700), (7500, 5900), (10000, 5700)], 4, 0.05, closed=False) + [(10000, 10000), (0, 10000)]
south = rough([(10000, 4300), (7500, 4150), (5000, 4300), (2500, 4200), (0, 4300)], 4, 0.05, closed=False) + [(0, 0), (10000, 0)]
write("harbour-channel", "a channel 1.4 km wide between two coasts; the threat comes out of the channel ahead.",
      [(4000, 5000), (5500, 5000)], [("north shore", north), ("south shore", south)], bearing=(70, 110), sector=10.0)

# 2. An archipelago: ten islands of every shape around a dog-leg route.
isl = []
for k, (x, y, r) in enumerate([(3500, 6200, 500), (5200, 6600, 380), (6900, 6000, 450), (2600, 4200, 420),
                               (4200, 3300, 520), (6200, 3600, 400), (7800, 4600, 350), (5600, 7900, 420),
                               (3000, 7600, 350), (7300, 7500, 300)]):
    isl.append((f"island {k}", blob(x, y, r, n=7, squash=rng.uniform(0.6, 1.0), rot=rng.uniform(0, 6.28))))
write("archipelago", "ten islands of every shape around a dog-leg route; the threat from any side.",
      [(4000, 4800), (4900, 5200), (5700, 5000)], isl, rocks=[(4500, 4300, 30), (5400, 5700, 25)], sector=70.0)

# 3. A long coastal transit: a 3 km run along a coast; the threat from the open sea.
coast = rough([(0, 6000), (2000, 6200), (4000, 5900), (6000, 6150), (8000, 5950), (10000, 6100)], 4, 0.06, closed=False) + [(10000, 10000), (0, 10000)]
write("coastal-transit", "a 3 km run along a coast 700 m to port; the threat from the open sea to the south.",
      [(3500, 5250), (5000, 5200), (6500, 5250)], [("coast", coast)], bearing=(120, 240), sector=30.0)

# 4. A strait with a choke point: two shores close to a 900 m gap the
#    route runs through; the threat waits in the bay beyond it.
west = rough([(3500, 10000), (3800, 6500), (4550, 4600), (3800, 2700), (3500, 0)], 3, 0.05, closed=False) + [(0, 0), (0, 10000)]
east_ = rough([(6500, 0), (6200, 2700), (5450, 4600), (6200, 6500), (6500, 10000)], 3, 0.05, closed=False) + [(10000, 10000), (10000, 0)]
write("strait-choke", "two shores close to a 900 m gap the route runs through; the threat waits in the bay beyond it.",
      [(5000, 3000), (5000, 4600), (5000, 5800)], [("west shore", west), ("east shore", east_)],
      bearing=(-20, 20), spawn=(3600.0, 4400.0), sector=10.0)

# 5. An open-sea convoy: no land, a 3 km route with one turn.
write("open-sea-convoy", "no land; a 3 km route with one turn; the threat from any side.",
      [(3500, 4400), (5000, 5000), (6500, 5000)], [], sector=70.0)

# 6. A large island between the HVU and the threat.
write("island-screen", "a 2 km island between the route and the threat, which comes from behind it.",
      [(4000, 4000), (5500, 4000)], [("screen", blob(4500, 5700, 1100, n=10, squash=0.75))], bearing=(-40, 40), sector=20.0)

# The training layouts: the same six kinds, geometry drawn at random.
TRAIN = ROOT / "training"
rng = random.Random(1_000_003)
U = rng.uniform


def training_layout(k):
    kind = k % 6
    name = f"train-{k:02d}"
    if kind == 0:  # a channel, its width and heading of the threat drawn
        half = U(550, 900)
        y0 = U(4600, 5400)
        n = rough([(0, y0 + half), (3300, y0 + half + U(-100, 100)), (6600, y0 + half + U(-100, 100)), (10000, y0 + half)], 4, 0.05, closed=False) + [(10000, 10000), (0, 10000)]
        s_ = rough([(10000, y0 - half), (6600, y0 - half + U(-100, 100)), (3300, y0 - half + U(-100, 100)), (0, y0 - half)], 4, 0.05, closed=False) + [(0, 0), (10000, 0)]
        x0 = U(3000, 4500)
        east = rng.random() < 0.5
        b = (70, 110) if east else (250, 290)
        route = [(x0, y0), (x0 + 1500, y0)] if east else [(x0 + 1500, y0), (x0, y0)]
        write(name, "a channel (training).", route, [("north shore", n), ("south shore", s_)], bearing=b, sector=10.0, where=TRAIN)
    elif kind == 1:  # scattered islands
        isl = []
        for j in range(rng.randint(6, 12)):
            for _ in range(50):
                x, y, r = U(1500, 8500), U(1500, 8500), U(200, 600)
                if math.hypot(x - 5000, y - 5000) > r + 500 and all(math.hypot(x - a, y - b2) > r + rb + 80 for a, b2, rb in isl):
                    isl.append((x, y, r))
                    break
        islands = [(f"island {j}", blob(x, y, r, n=7, squash=U(0.6, 1.0), rot=U(0, 6.28))) for j, (x, y, r) in enumerate(isl)]
        a = U(0, 6.28)
        route = [(5000 - 750 * math.cos(a), 5000 - 750 * math.sin(a)), (5000 + 750 * math.cos(a), 5000 + 750 * math.sin(a))]
        write(name, "scattered islands (training).", route, islands, sector=70.0, where=TRAIN)
    elif kind == 2:  # a coast to one side
        off = U(600, 1000)
        coast = rough([(0, 5200 + off), (2500, 5200 + off + U(-150, 150)), (5000, 5200 + off + U(-150, 150)), (7500, 5200 + off + U(-150, 150)), (10000, 5200 + off)], 4, 0.06, closed=False) + [(10000, 10000), (0, 10000)]
        L = U(1500, 3000)
        write(name, "a coast to port (training).", [(5000 - L / 2, 5200), (5000 + L / 2, 5200)], [("coast", coast)], bearing=(U(110, 150), U(210, 250)), sector=30.0, where=TRAIN)
    elif kind == 3:  # a choke point
        gap = U(400, 600)
        yc = U(4300, 5000)
        w = rough([(3300, 10000), (3700, yc + 1800), (5000 - gap, yc), (3700, yc - 1800), (3300, 0)], 3, 0.05, closed=False) + [(0, 0), (0, 10000)]
        e = rough([(6700, 0), (6300, yc - 1800), (5000 + gap, yc), (6300, yc + 1800), (6700, 10000)], 3, 0.05, closed=False) + [(10000, 10000), (10000, 0)]
        write(name, "a choke point (training).", [(5000, yc - 1500), (5000, yc), (5000, yc + 1200)], [("west shore", w), ("east shore", e)], bearing=(-20, 20), spawn=(3300.0, 4200.0), sector=10.0, where=TRAIN)
    elif kind == 4:  # open sea, a longer route with a turn
        a = U(0, 6.28)
        t = a + U(-0.6, 0.6)
        p0 = (5000 - 1500 * math.cos(a), 5000 - 1500 * math.sin(a))
        write(name, "open sea (training).", [p0, (5000, 5000), (5000 + 1500 * math.cos(t), 5000 + 1500 * math.sin(t))], [], sector=70.0, where=TRAIN)
    else:  # a big island between the route and the threat
        side = 1 if rng.random() < 0.5 else -1
        write(name, "a screening island (training).", [(4200, 5000), (5700, 5000)],
              [("screen", blob(U(4300, 5300), 5000 + side * U(1400, 1800), U(700, 1100), n=10, squash=0.75))],
              bearing=(-40, 40) if side > 0 else (140, 220), sector=20.0, where=TRAIN)


for k in range(12):
    training_layout(k)
print("wrote", sorted(p.name for p in HERE.glob("*.toml")), sorted(p.name for p in TRAIN.glob("*.toml")))
