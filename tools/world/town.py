"""Procedural towns: roads, ground materials, buildings, trees, walls and vehicles.

Everything is built in a town-local frame and the whole town is then turned by a random angle
about the origin (the town centre) into the world frame: right-handed, x east, y north, z up,
metres, ground at z = 0. Roads are analytic pieces (straight lines and circular arcs); the ground
material of any point comes from `Town.surface`, which both the material map (rendering) and the
static ground truth use, so the two always agree.

Right-hand traffic: a road piece's reference line is its centre line (between the directions);
its `n_fwd` lanes driving along +s lie on the right of it (d < 0), its `n_bwd` lanes on the left.
"""
import math

import numpy as np

LANE = 3.5
# Ground materials (the material map's codes).
GRASS, DIRT, SIDEWALK, ROAD, WHITE, YELLOW = range(6)
MATERIALS = ("grass", "dirt", "sidewalk", "road", "white marking", "yellow marking")

MAP_CELL = 0.2       # material map cell, metres
MAP_HALF = 150.0     # the material map covers [-MAP_HALF, MAP_HALF]^2 around the town centre
BUILD_RADIUS = 160.0  # buildings, trees and walls are placed within this distance of the centre
POPULATE_RADIUS = 115.0  # vehicles within this distance of the centre
JUNCTION_MARGIN = 1.0  # markings stop this far (plus the sidewalk) before another road's asphalt

# Box kinds (the renderer shades buildings with windows).
BUILDING, TRUNK, CANOPY, WALL, VEHICLE_BODY, VEHICLE_GLASS, VEHICLE_DARK = range(7)
# Vehicle types.
CAR, VAN, TRUCK, BUS = range(4)
VEHICLE_TYPES = ("car", "van", "truck", "bus")


class NoRoom(RuntimeError):
    """A town without room for the scene's vehicles; the scene draws another variant."""


def rng_for(seed, stream):
    """An independent generator per (seed, stream): changing one part of the world (say, the
    vehicles) does not shift the random numbers of another. Any integer seed is accepted."""
    s = int(seed)
    return np.random.default_rng([abs(s), 1 if s < 0 else 0, int(stream)])


def wrap_angle(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


class Piece:
    """One analytic road piece. Local coordinates of a point: s along the piece (0 to
    `length`), d to the left of the direction of travel (+s).

    kind "line": p0, unit direction u, length.  kind "arc": centre c, radius r, start angle
    th0 (of the radius vector), signed sweep (> 0 counter-clockwise)."""

    def __init__(self, kind, group, n_fwd, n_bwd, sidewalk, lines, dash_phase, **geo):
        self.kind, self.group = kind, group
        self.n_fwd, self.n_bwd, self.sidewalk = n_fwd, n_bwd, sidewalk
        self.wr, self.wl = n_fwd * LANE, n_bwd * LANE
        self.lines = lines  # [(d0, half_width, colour code, dashed)]
        self.dash_phase = dash_phase
        if kind == "line":
            self.p0 = np.asarray(geo["p0"], dtype=np.float64)
            self.u = np.asarray(geo["u"], dtype=np.float64)
            self.u = self.u / np.linalg.norm(self.u)
            self.length = float(geo["length"])
        else:
            self.c = np.asarray(geo["c"], dtype=np.float64)
            self.r = float(geo["r"])
            self.th0 = float(geo["th0"])
            self.sweep = float(geo["sweep"])
            self.sgn = 1.0 if self.sweep > 0 else -1.0
            self.length = abs(self.sweep) * self.r

    def sd(self, q, pad=0.0):
        """(s, d, inside) of points q [n, 2]; inside: s within [-pad, length + pad]."""
        if self.kind == "line":
            v = q - self.p0
            s = v[:, 0] * self.u[0] + v[:, 1] * self.u[1]
            d = v[:, 1] * self.u[0] - v[:, 0] * self.u[1]
            inside = (s >= -pad) & (s <= self.length + pad)
            return s, d, inside
        v = q - self.c
        rho = np.hypot(v[:, 0], v[:, 1])
        phi = np.arctan2(v[:, 1], v[:, 0])
        a = (self.sgn * (phi - self.th0)) % (2 * math.pi)
        # angles just before the start come out near 2 pi: bring them to small negatives
        a = np.where(a > math.pi + abs(self.sweep) / 2, a - 2 * math.pi, a)
        s = a * self.r
        d = self.sgn * (self.r - rho)
        inside = (s >= -pad) & (s <= self.length + pad)
        return s, d, inside

    def point(self, s, d=0.0):
        """(xy [.., 2], heading of +s) at local coordinates (s, d)."""
        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        if self.kind == "line":
            n = np.array([-self.u[1], self.u[0]])
            xy = self.p0 + s[..., None] * self.u + d[..., None] * n
            heading = np.full(np.broadcast(s, d).shape, math.atan2(self.u[1], self.u[0]))
            return xy, heading
        th = self.th0 + self.sgn * s / self.r
        rad = self.r - self.sgn * d
        xy = self.c + np.stack([rad * np.cos(th), rad * np.sin(th)], axis=-1)
        return xy, wrap_angle(th + self.sgn * math.pi / 2)

    def s_range(self, radius):
        """The s interval of the reference line within `radius` of the origin (arcs: all)."""
        if self.kind != "line":
            return 0.0, self.length
        b = float(self.p0 @ self.u)
        c = float(self.p0 @ self.p0) - radius * radius
        disc = b * b - c
        if disc <= 0:
            return 0.0, -1.0
        root = math.sqrt(disc)
        return max(0.0, -b - root), min(self.length, -b + root)


def _road_lines(n_fwd, n_bwd, centre_colour, double_centre, rng):
    """The painted lines of a road: centre, dashed lane lines, solid edges."""
    lines = []
    if double_centre:
        hw = 0.075
        lines += [(0.2, hw, centre_colour, False), (-0.2, hw, centre_colour, False)]
    else:
        lines.append((0.0, float(rng.uniform(0.08, 0.12)), centre_colour, False))
    hw = float(rng.uniform(0.075, 0.1))
    for k in range(1, n_fwd):
        lines.append((-k * LANE, hw, WHITE, True))
    for k in range(1, n_bwd):
        lines.append((k * LANE, hw, WHITE, True))
    inset = float(rng.uniform(0.2, 0.35))
    lines.append((-(n_fwd * LANE - inset), hw, WHITE, False))
    lines.append((n_bwd * LANE - inset, hw, WHITE, False))
    return lines


def obb_overlap(c, h, yaw, cs, hs, yaws, margin=0.0):
    """Which of the oriented rectangles (cs [n, 2], half sizes hs [n, 2], yaws [n]) overlap the
    rectangle (c, h, yaw), each grown by `margin` (separating axis test)."""
    if len(cs) == 0:
        return np.zeros(0, dtype=bool)
    u1 = np.array([math.cos(yaw), math.sin(yaw)])
    v1 = np.array([-u1[1], u1[0]])
    uj = np.stack([np.cos(yaws), np.sin(yaws)], axis=1)
    vj = np.stack([-uj[:, 1], uj[:, 0]], axis=1)
    dv = cs - np.asarray(c)
    sep = np.zeros(len(cs), dtype=bool)
    for ax in (u1[None, :], v1[None, :], uj, vj):
        dist = np.abs(np.sum(dv * ax, axis=1))
        r1 = h[0] * np.abs(ax @ u1) + h[1] * np.abs(ax @ v1)
        r2 = hs[:, 0] * np.abs(np.sum(uj * ax, axis=1)) + hs[:, 1] * np.abs(np.sum(vj * ax, axis=1))
        sep |= dist > r1 + r2 + 2 * margin
    return ~sep


def rect_points(c, h, yaw, n=5, grow=0.0):
    """A grid of n x n points over the rectangle grown by `grow` (corners included)."""
    a = np.linspace(-1.0, 1.0, n)
    gx, gy = np.meshgrid(a * (h[0] + grow), a * (h[1] + grow), indexing="ij")
    cy, sy = math.cos(yaw), math.sin(yaw)
    x = c[0] + gx * cy - gy * sy
    y = c[1] + gx * sy + gy * cy
    return np.stack([x.ravel(), y.ravel()], axis=1)


class Boxes:
    """Oriented boxes standing on (or above) the ground, rotated about z: centre [n, 3] (the
    box's middle), half sizes [n, 3] (along its own x, y, z), yaw [n], colour [n, 3] in 0..1,
    kind [n], owner [n] (a vehicle's index, -1 for static boxes), window [n, 2] (floor height
    and window spacing of a building's facade; 0 for none)."""

    FIELDS = ("centre", "half", "yaw", "colour", "kind", "owner", "window")

    def __init__(self, **arrays):
        for f in self.FIELDS:
            setattr(self, f, arrays[f])

    @classmethod
    def from_list(cls, rows):
        """rows: dicts with x, y, z0 (bottom), length, width, height, yaw, colour, kind, owner,
        window (optional)."""
        if not rows:
            return cls(centre=np.zeros((0, 3)), half=np.zeros((0, 3)), yaw=np.zeros(0),
                       colour=np.zeros((0, 3)), kind=np.zeros(0, np.int32), owner=np.zeros(0, np.int32),
                       window=np.zeros((0, 2)))
        centre = np.array([[r["x"], r["y"], r["z0"] + r["height"] / 2] for r in rows], dtype=np.float64)
        half = np.array([[r["length"] / 2, r["width"] / 2, r["height"] / 2] for r in rows], dtype=np.float64)
        return cls(centre=centre, half=half, yaw=np.array([r["yaw"] for r in rows], dtype=np.float64),
                   colour=np.array([r["colour"] for r in rows], dtype=np.float64),
                   kind=np.array([r["kind"] for r in rows], dtype=np.int32),
                   owner=np.array([r.get("owner", -1) for r in rows], dtype=np.int32),
                   window=np.array([r.get("window", (0.0, 0.0)) for r in rows], dtype=np.float64))

    def __len__(self):
        return len(self.yaw)

    def concat(self, other):
        return Boxes(**{f: np.concatenate([getattr(self, f), getattr(other, f)]) for f in self.FIELDS})

    def corners(self):
        """[n, 8, 3] world corners."""
        sx = np.array([-1, 1, 1, -1, -1, 1, 1, -1], dtype=np.float64)
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], dtype=np.float64)
        sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=np.float64)
        lx = sx[None] * self.half[:, :1]
        ly = sy[None] * self.half[:, 1:2]
        lz = sz[None] * self.half[:, 2:3]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        return np.stack([self.centre[:, :1] + lx * c - ly * s, self.centre[:, 1:2] + lx * s + ly * c,
                         self.centre[:, 2:3] + lz], axis=2)


# Colours (RGB 0..1).
_SATURATED = [(0.70, 0.08, 0.08), (0.08, 0.20, 0.62), (0.10, 0.45, 0.18), (0.85, 0.70, 0.10),
              (0.85, 0.38, 0.06), (0.45, 0.10, 0.45), (0.05, 0.50, 0.60), (0.55, 0.05, 0.15),
              (0.20, 0.55, 0.85), (0.60, 0.75, 0.15)]
_NEUTRAL = [(0.92, 0.92, 0.92), (0.08, 0.08, 0.09), (0.62, 0.64, 0.66), (0.35, 0.36, 0.38),
            (0.80, 0.78, 0.72), (0.22, 0.22, 0.25), (0.50, 0.44, 0.36)]
_BUILDING = [(0.62, 0.30, 0.22), (0.80, 0.72, 0.58), (0.88, 0.85, 0.78), (0.58, 0.58, 0.56),
             (0.70, 0.70, 0.72), (0.45, 0.40, 0.36), (0.78, 0.66, 0.42), (0.60, 0.70, 0.78),
             (0.86, 0.80, 0.62), (0.52, 0.30, 0.28), (0.40, 0.45, 0.50), (0.93, 0.93, 0.90)]
_WALL = [(0.62, 0.60, 0.56), (0.55, 0.32, 0.24), (0.50, 0.38, 0.24), (0.75, 0.74, 0.70)]


def _jitter_colour(rng, base, amount=0.06):
    return tuple(float(v) for v in np.clip(np.asarray(base) * (1 + rng.uniform(-amount, amount, 3)), 0, 1))


def vehicle_colour(rng):
    pal = _SATURATED if rng.random() < 0.45 else _NEUTRAL
    return _jitter_colour(rng, pal[rng.integers(len(pal))], 0.08)


def vehicle_size(rng, vtype):
    if vtype == CAR:
        return rng.uniform(3.8, 5.0), rng.uniform(1.7, 2.1), rng.uniform(1.4, 1.7)
    if vtype == VAN:
        return rng.uniform(4.8, 6.0), rng.uniform(1.9, 2.2), rng.uniform(1.9, 2.5)
    if vtype == TRUCK:
        return rng.uniform(7.0, 11.0), rng.uniform(2.3, 2.55), rng.uniform(3.0, 3.8)
    return rng.uniform(10.0, 12.0), rng.uniform(2.45, 2.6), rng.uniform(3.0, 3.4)


def vehicle_parts(v, index):
    """A vehicle's boxes in its own frame, placed in the world: chassis (dark, wheels), body,
    glass band (cabin windows) and roof, or a cab and cargo box for trucks."""
    L, W, H = v["length"], v["width"], v["height"]
    col = v["colour"]
    glass = (0.10, 0.13, 0.17)
    dark = (0.05, 0.05, 0.05)
    parts = []  # (x offset, length, width, z0, height, colour, kind)
    t = v["type"]
    parts.append((0.0, L * 0.84, W - 0.08, 0.0, 0.34, dark, VEHICLE_DARK))
    if t == CAR:
        top = H * 0.58
        parts.append((0.0, L, W, 0.30, top - 0.30, col, VEHICLE_BODY))
        cab = L * v["cabin"]
        parts.append((-L * 0.06, cab, W - 0.12, top, H * 0.33, glass, VEHICLE_GLASS))
        parts.append((-L * 0.07, cab * 0.9, W - 0.16, top + H * 0.33, H - top - H * 0.33, col, VEHICLE_BODY))
    elif t == VAN:
        top = H * 0.5
        parts.append((0.0, L, W, 0.30, top - 0.30, col, VEHICLE_BODY))
        parts.append((0.02 * L, L * 0.96, W - 0.06, top, H * 0.25, glass, VEHICLE_GLASS))
        parts.append((0.0, L * 0.94, W - 0.08, top + H * 0.25, H - top - H * 0.25, col, VEHICLE_BODY))
    elif t == BUS:
        top = H * 0.42
        parts.append((0.0, L, W, 0.30, top - 0.30, col, VEHICLE_BODY))
        parts.append((0.0, L - 0.1, W - 0.04, top, H * 0.36, glass, VEHICLE_GLASS))
        parts.append((0.0, L, W, top + H * 0.36, H - top - H * 0.36, col, VEHICLE_BODY))
    else:  # truck: cab at the front, cargo box behind
        cab_len = 2.3
        parts.append((L / 2 - cab_len / 2, cab_len, W, 0.30, 1.2, col, VEHICLE_BODY))
        parts.append((L / 2 - cab_len / 2 + 0.05, cab_len - 0.1, W - 0.06, 1.5, 0.8, glass, VEHICLE_GLASS))
        parts.append((L / 2 - cab_len / 2, cab_len - 0.2, W - 0.04, 2.3, 0.5, col, VEHICLE_BODY))
        cargo = v["cargo"]
        parts.append((-cab_len / 2 - 0.1, L - cab_len - 0.2, W, 0.5, H - 0.5, cargo, VEHICLE_BODY))
    c, s = math.cos(v["yaw"]), math.sin(v["yaw"])
    rows = []
    for dx, length, width, z0, height, colour, kind in parts:
        rows.append(dict(x=v["x"] + dx * c, y=v["y"] + dx * s, z0=z0, length=length, width=width,
                         height=max(height, 0.05), yaw=v["yaw"], colour=colour, kind=kind, owner=index))
    return rows


class Town:
    """A town for one seed. Attributes: layout, rotation (radians, town-local to world), pieces
    (town-local), static (Boxes, world), vehicles (list of dicts, world: x, y, yaw, length,
    width, height, type, colour, driving, group), ego (index of the vehicle nearest the
    centre chosen as the ego), palette (ground colours)."""

    def __init__(self, seed, variant=0):
        """`variant` > 0 draws another town for the same seed (Scene takes the next variant when
        a town has no room for its agents, so that every seed gives a valid scene)."""
        self.seed = int(seed)
        self.variant = int(variant)
        v = 1000 * self.variant
        rng = rng_for(seed, 1 + v)
        self.rotation = float(rng.uniform(-math.pi, math.pi))
        self._rc, self._rs = math.cos(self.rotation), math.sin(self.rotation)
        self._make_roads(rng)
        self._make_ground(rng)
        self._material = None
        self._make_static(rng_for(seed, 2 + v))
        self._make_vehicles(rng_for(seed, 3 + v))

    # ---- frames --------------------------------------------------------------------------
    def to_local(self, pts):
        pts = np.asarray(pts, dtype=np.float64)
        x, y = pts[..., 0], pts[..., 1]
        return np.stack([x * self._rc + y * self._rs, -x * self._rs + y * self._rc], axis=-1)

    def to_world(self, pts):
        pts = np.asarray(pts, dtype=np.float64)
        x, y = pts[..., 0], pts[..., 1]
        return np.stack([x * self._rc - y * self._rs, x * self._rs + y * self._rc], axis=-1)

    # ---- roads ---------------------------------------------------------------------------
    def _make_roads(self, rng):
        self.layout = ("crossroads", "tjunction", "straight", "curved", "grid")[rng.integers(5)]
        centre_colour = YELLOW if rng.random() < 0.6 else WHITE
        double_centre = bool(rng.random() < 0.35)
        sidewalk = float(rng.uniform(2.0, 3.0))
        far = 420.0
        pieces = []

        def lanes():
            return [(1, 1), (1, 2), (2, 1), (2, 2)][rng.choice(4, p=[0.35, 0.12, 0.12, 0.41])]

        def line(group, p0, angle, length, cfg=None):
            nf, nb = cfg or lanes()
            pieces.append(Piece("line", group, nf, nb, sidewalk,
                                _road_lines(nf, nb, centre_colour, double_centre, rng),
                                float(rng.uniform(0, 8)), p0=p0, u=(math.cos(angle), math.sin(angle)),
                                length=length))

        if self.layout == "crossroads":
            line(0, (-far, 0.0), 0.0, 2 * far)
            b = math.pi / 2 + rng.uniform(-0.3, 0.3)
            line(1, (-far * math.cos(b), -far * math.sin(b)), b, 2 * far)
        elif self.layout == "tjunction":
            line(0, (-far, 0.0), 0.0, 2 * far)
            b = (math.pi / 2 + rng.uniform(-0.3, 0.3)) * (1 if rng.random() < 0.5 else -1)
            line(1, (0.0, 0.0), b, far)
        elif self.layout == "straight":
            line(0, (-far, 0.0), 0.0, 2 * far)
        elif self.layout == "curved":
            r = float(rng.uniform(40.0, 120.0))
            sweep = float(rng.uniform(math.radians(60), math.radians(160)))
            sgn = 1.0 if rng.random() < 0.5 else -1.0
            nf, nb = lanes()
            lines = _road_lines(nf, nb, centre_colour, double_centre, rng)
            phase = float(rng.uniform(0, 8))
            # arc through the origin with its tangent along +x there
            c = np.array([0.0, sgn * r])
            mid = -sgn * math.pi / 2
            th0 = mid - sgn * sweep / 2
            th1 = mid + sgn * sweep / 2
            start = c + r * np.array([math.cos(th0), math.sin(th0)])
            end = c + r * np.array([math.cos(th1), math.sin(th1)])
            h0, h1 = th0 + sgn * math.pi / 2, th1 + sgn * math.pi / 2
            u0 = np.array([math.cos(h0), math.sin(h0)])
            u1 = np.array([math.cos(h1), math.sin(h1)])
            pieces.append(Piece("line", 0, nf, nb, sidewalk, lines, phase, p0=start - far * u0, u=u0, length=far))
            pieces.append(Piece("arc", 0, nf, nb, sidewalk, lines, phase + far, c=c, r=r, th0=th0,
                                sweep=sgn * sweep))
            pieces.append(Piece("line", 0, nf, nb, sidewalk, lines, phase + far + r * sweep, p0=end, u=u1,
                                length=far))
        else:  # grid: two roads each way, four crossroads
            b = float(rng.uniform(60.0, 100.0))
            if rng.random() < 0.5:
                x0, y0 = (0.0 if rng.random() < 0.5 else -b), (0.0 if rng.random() < 0.5 else -b)
            else:
                x0, y0 = -float(rng.uniform(0.2, 0.8)) * b, (0.0 if rng.random() < 0.5 else -b)
            cfg_x, cfg_y = lanes(), lanes()
            line(0, (-far, y0), 0.0, 2 * far, cfg_x)
            line(1, (-far, y0 + b), 0.0, 2 * far, cfg_x)
            line(2, (x0, -far), math.pi / 2, 2 * far, cfg_y)
            line(3, (x0 + b, -far), math.pi / 2, 2 * far, cfg_y)
        self.pieces = pieces

    def _make_ground(self, rng):
        """Grass with patches of dirt: a sum of random waves thresholded; ground colours."""
        k = rng.normal(size=(6, 2))
        k = k / np.linalg.norm(k, axis=1, keepdims=True) * (2 * math.pi / rng.uniform(25, 90, (6, 1)))
        self._waves = (k, rng.uniform(0, 2 * math.pi, 6), rng.uniform(0.5, 1.0, 6))
        self._dirt_level = float(rng.uniform(0.9, 2.2))
        grass = np.array([0.30, 0.48, 0.18]) * rng.uniform(0.8, 1.15, 3)
        dirt = np.array([0.50, 0.42, 0.30]) * rng.uniform(0.85, 1.1, 3)
        sidewalk = np.array([0.70, 0.70, 0.68]) * rng.uniform(0.92, 1.06)
        asphalt = np.array([0.26, 0.26, 0.27]) * rng.uniform(0.75, 1.25)
        white = np.array([0.90, 0.90, 0.88])
        yellow = np.array([0.90, 0.72, 0.15])
        self.palette = np.clip(np.stack([grass, dirt, sidewalk, asphalt, white, yellow]), 0, 1)

    def surface(self, pts, grow=0.0):
        """Material codes [n] u8 of world points [n, 2]. `grow` widens (and lengthens the dashes
        of) the painted lines by that much on each side: the static ground truth takes half a
        cell so that a line thinner than a cell marks the cells it passes through."""
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        return self._overlay_roads(pts, self._ground_only(pts), grow)

    def _overlay_roads(self, pts, out, grow=0.0):
        """Sidewalks, asphalt and markings drawn over the ground codes `out` (changed in place)."""
        q = self.to_local(pts)
        n = len(q)
        side = np.zeros(n, dtype=bool)
        asphalt = np.zeros(n, dtype=bool)
        groups = sorted({p.group for p in self.pieces})
        near = {g: np.zeros(n, dtype=bool) for g in groups}  # asphalt grown by the junction margin
        marks = []
        for p in self.pieces:
            s, d, inside = p.sd(q, pad=p.sidewalk + JUNCTION_MARGIN)
            strict = inside & (s >= 0) & (s <= p.length)
            a = strict & (d >= -p.wr) & (d <= p.wl)
            asphalt |= a
            side |= strict & (d >= -p.wr - p.sidewalk) & (d <= p.wl + p.sidewalk)
            m = p.sidewalk + JUNCTION_MARGIN
            near[p.group] |= inside & (d >= -p.wr - m) & (d <= p.wl + m)
            for d0, hw, colour, dashed in p.lines:
                hit = a & (np.abs(d - d0) <= hw + grow)
                if dashed:
                    hit &= ((s + p.dash_phase + grow) % 9.0) < 3.0 + 2 * grow
                if hit.any():
                    marks.append((p.group, hit, colour))
        out[side] = SIDEWALK
        out[asphalt] = ROAD
        for g, hit, colour in marks:
            blocked = np.zeros(n, dtype=bool)
            for g2 in groups:
                if g2 != g:
                    blocked |= near[g2]
            out[hit & ~blocked] = colour
        return out

    def near_road(self, pts, pad):
        """Points within about `pad` of some road's asphalt or sidewalk."""
        q = self.to_local(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
        out = np.zeros(len(q), dtype=bool)
        for p in self.pieces:
            s, d, inside = p.sd(q, pad=pad)
            out |= inside & (d >= -p.wr - p.sidewalk - pad) & (d <= p.wl + p.sidewalk + pad)
        return out

    def material_map(self):
        """(codes [n, n] u8, x0, y0, cell): cell (i, j) covers x in [x0 + j cell, x0 + (j+1) cell),
        y in [y0 + i cell, ...) of the world frame. Rasterised once (cached): the ground field
        over the whole map (separably), the roads only in coarse blocks near them."""
        if self._material is not None:
            return self._material
        n = int(round(2 * MAP_HALF / MAP_CELL))
        x0 = y0 = -MAP_HALF
        centres = x0 + (np.arange(n) + 0.5) * MAP_CELL
        # the ground field: sin(kx x + ky y + ph) = sin(kx x) cos(ky y + ph) + cos(kx x) sin(ky y + ph)
        k, ph, amp = self._waves
        kw = self.to_world(k)  # k . to_local(p) = to_world(k) . p
        field = np.zeros((n, n))
        for i in range(len(ph)):
            a = kw[i, 0] * centres
            b = kw[i, 1] * centres + ph[i]
            field += amp[i] * (np.outer(np.cos(b), np.sin(a)) + np.outer(np.sin(b), np.cos(a)))
        codes = np.where(field > self._dirt_level, DIRT, GRASS).astype(np.uint8)
        del field
        block = 10  # coarse blocks of 10 x 10 cells
        nb = n // block
        cc = x0 + (np.arange(nb) + 0.5) * block * MAP_CELL
        gx, gy = np.meshgrid(cc, cc, indexing="xy")
        coarse = self.near_road(np.stack([gx.ravel(), gy.ravel()], 1), pad=block * MAP_CELL * 0.75)
        fine = np.repeat(np.repeat(coarse.reshape(nb, nb), block, 0), block, 1).ravel()
        flat = codes.ravel()
        idx = np.nonzero(fine)[0]
        for start in range(0, len(idx), 400_000):
            sel = idx[start:start + 400_000]
            pts = np.stack([centres[sel % n], centres[sel // n]], 1)
            flat[sel] = self._overlay_roads(pts, flat[sel])
        self._material = (flat.reshape(n, n), x0, y0, MAP_CELL)
        return self._material

    def _ground_only(self, pts):
        q = self.to_local(pts)
        k, ph, amp = self._waves
        field = np.zeros(len(q))
        for i in range(len(ph)):
            field += amp[i] * np.sin(q[:, 0] * k[i, 0] + q[:, 1] * k[i, 1] + ph[i])
        return np.where(field > self._dirt_level, DIRT, GRASS).astype(np.uint8)

    def material_at(self, pts):
        """Material map lookup (nearest cell) of world points [n, 2]; outside the map, grass/dirt."""
        codes, x0, y0, cell = self.material_map()
        n = codes.shape[0]
        j = np.floor((pts[:, 0] - x0) / cell).astype(np.int64)
        i = np.floor((pts[:, 1] - y0) / cell).astype(np.int64)
        ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        out = np.zeros(len(pts), dtype=np.uint8)
        out[ok] = codes[i[ok], j[ok]]
        if (~ok).any():
            out[~ok] = self._ground_only(pts[~ok])
        return out

    # ---- buildings, trees, walls ---------------------------------------------------------
    def _free_ground(self, pts_local):
        """All points on grass/dirt (not road or sidewalk)? Points in the town-local frame."""
        return bool((self.surface(self.to_world(pts_local)) <= DIRT).all())

    def _make_static(self, rng):
        rows = []
        foot_c, foot_h, foot_y = [], [], []  # building/wall/canopy footprints (town-local)

        def free(c, h, yaw, margin):
            if not foot_c:
                return True
            return not obb_overlap(c, h, yaw, np.array(foot_c), np.array(foot_h), np.array(foot_y), margin).any()

        def add(c, length, width, z0, height, yaw, colour, kind, window=(0.0, 0.0), footprint=True):
            w = self.to_world(np.asarray(c))
            rows.append(dict(x=float(w[0]), y=float(w[1]), z0=z0, length=length, width=width, height=height,
                             yaw=float(wrap_angle(yaw + self.rotation)), colour=colour, kind=kind, window=window))
            if footprint:
                foot_c.append(np.asarray(c, dtype=np.float64))
                foot_h.append(np.array([length / 2, width / 2]))
                foot_y.append(yaw)

        tall = rng.uniform(0.6, 1.8)  # per-town skyline: > 1 gives more tall buildings
        tree_density = rng.uniform(0.2, 0.9)
        for p in self.pieces:
            s_lo, s_hi = p.s_range(BUILD_RADIUS)
            if s_hi <= s_lo:
                continue
            for side in (1.0, -1.0):
                edge = (p.wl if side > 0 else p.wr) + p.sidewalk
                cursor = s_lo + rng.uniform(0, 10)
                while cursor < s_hi:
                    gap = rng.uniform(1.0, 8.0) if rng.random() > 0.18 else rng.uniform(12.0, 35.0)
                    width = rng.uniform(6.0, 40.0)
                    depth = rng.uniform(8.0, 30.0)
                    setback = rng.uniform(1.0, 5.0)
                    s_mid = cursor + gap + width / 2
                    gap_start = cursor
                    cursor = s_mid + width / 2
                    xy, heading = p.point(s_mid, side * (edge + setback + depth / 2))
                    h = np.array([width / 2, depth / 2])
                    if free(xy, h, heading, 0.5) and self._free_ground(rect_points(xy, h, heading, 6, 0.3)):
                        height = 4.0 + 21.0 * rng.random() ** (1.6 / tall)
                        colour = _jitter_colour(rng, _BUILDING[rng.integers(len(_BUILDING))], 0.08)
                        window = (0.0, 0.0) if rng.random() < 0.15 else \
                            (float(rng.uniform(2.8, 3.6)), float(rng.uniform(2.2, 4.0)))
                        add(xy, width, depth, 0.0, height, heading, colour, BUILDING, window)
                    # a wall or fence in the gap before it
                    wall_len = gap - 0.6
                    if wall_len > 3.0 and rng.random() < 0.35:
                        wsb = rng.uniform(0.4, 1.5)
                        wxy, wh = p.point(gap_start + gap / 2, side * (edge + wsb))
                        wdim = np.array([wall_len / 2, 0.15])
                        if free(wxy, wdim, wh, 0.05) and self._free_ground(rect_points(wxy, wdim, wh, 5, 0.1)):
                            colour = _jitter_colour(rng, _WALL[rng.integers(len(_WALL))], 0.08)
                            add(wxy, wall_len, 0.3, 0.0, float(rng.uniform(1.0, 2.4)), wh, colour, WALL)
                # street trees just outside the sidewalk
                if rng.random() < tree_density:
                    ts = s_lo + rng.uniform(0, 8)
                    step = rng.uniform(7.0, 16.0)
                    while ts < s_hi:
                        self._try_tree(rng, p.point(ts, side * (edge + rng.uniform(0.5, 1.2)))[0], add, free)
                        ts += step * rng.uniform(0.8, 1.25)
        # trees scattered over open ground
        for _ in range(int(rng.integers(30, 120))):
            r = BUILD_RADIUS * math.sqrt(rng.random())
            a = rng.uniform(0, 2 * math.pi)
            self._try_tree(rng, np.array([r * math.cos(a), r * math.sin(a)]), add, free)
        self.static = Boxes.from_list(rows)

    def _try_tree(self, rng, xy, add, free):
        trunk_h = rng.uniform(1.8, 3.2)
        crown = rng.uniform(2.2, 5.0)
        crown_h = rng.uniform(2.0, 4.5)
        yaw = rng.uniform(0, math.pi / 2)
        hc = np.array([crown / 2, crown / 2])
        if not free(xy, hc, yaw, 0.2):
            return
        if not self._free_ground(rect_points(xy, np.array([0.3, 0.3]), yaw, 3, 0.0)):
            return
        green = _jitter_colour(rng, (0.16, 0.36, 0.12), 0.25)
        tw = rng.uniform(0.25, 0.5)
        add(xy, tw, tw, 0.0, trunk_h + 0.3, yaw, (0.30, 0.22, 0.14), TRUNK, footprint=False)
        add(xy, crown, crown, trunk_h, crown_h, yaw, green, CANOPY)
        if rng.random() < 0.5:  # a smaller top so the crown looks rounder
            add(xy, crown * 0.6, crown * 0.6, trunk_h + crown_h, crown_h * 0.35, yaw + 0.4, green, CANOPY,
                footprint=False)

    # ---- vehicles ------------------------------------------------------------------------
    def _make_vehicles(self, rng):
        vehicles = []  # town-local x, y, yaw

        def footprints():
            if not vehicles:
                return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
            return (np.array([[v["x"], v["y"]] for v in vehicles]),
                    np.array([[v["length"] / 2, v["width"] / 2] for v in vehicles]),
                    np.array([v["yaw"] for v in vehicles]))

        state = {"fp": footprints()}

        def try_add(p, s, d, heading, vtype, driving, lane):
            L, W, H = vehicle_size(rng, vtype)
            xy, _ = p.point(s, d)
            c, h = xy, np.array([L / 2, W / 2])
            cs, hs, ys = state["fp"]
            if obb_overlap(c, h, heading, cs, hs, ys, 0.25).any():
                return False
            if math.hypot(*xy) > POPULATE_RADIUS:
                return False
            if not driving:
                # parked cars stay off other roads' junction areas
                code = self._junction_clear(p, xy)
                if not code:
                    return False
            vehicles.append(dict(x=float(xy[0]), y=float(xy[1]), yaw=float(heading), length=L, width=W,
                                 height=H, type=vtype, colour=vehicle_colour(rng), driving=driving,
                                 group=p.group, lane=lane, cabin=float(rng.uniform(0.5, 0.62)),
                                 cargo=_jitter_colour(rng, _NEUTRAL[rng.integers(3)], 0.05)))
            state["fp"] = footprints()
            return True

        def pick_type(driving):
            if not driving:
                return CAR if rng.random() < 0.85 else VAN
            u = rng.random()
            return CAR if u < 0.74 else VAN if u < 0.9 else TRUCK if u < 0.96 else BUS

        # lane length near the centre, for a per-town density with 15-40 vehicles within 60 m
        lane_len = 0.0
        for p in self.pieces:
            lo, hi = p.s_range(60.0)
            lane_len += max(0.0, hi - lo) * (p.n_fwd + p.n_bwd)
        target = rng.uniform(16, 34)
        spacing = max(7.0, lane_len / target)
        parked_share = rng.uniform(0.0, 0.35)
        # parked along the road edges
        for p in self.pieces:
            lo, hi = p.s_range(POPULATE_RADIUS)
            for side in (1.0, -1.0):
                if hi <= lo or rng.random() > parked_share * 2.2:
                    continue
                s = lo + rng.uniform(0, 10)
                edge = p.wl if side > 0 else p.wr
                while s < hi:
                    vtype = pick_type(False)
                    d = side * (edge - 1.15 - rng.uniform(0.0, 0.15))
                    travel = 0.0 if side < 0 else math.pi
                    if rng.random() < 0.1:
                        travel += math.pi
                    _, base = p.point(s, d)
                    heading = float(wrap_angle(base + travel + rng.normal(0, math.radians(2))))
                    if rng.random() < 0.8:
                        try_add(p, s, d, heading, vtype, False, -1)
                    s += rng.uniform(5.5, 14.0)
        # driving, in their lanes
        for p in self.pieces:
            lo, hi = p.s_range(POPULATE_RADIUS)
            if hi <= lo:
                continue
            for lane in range(p.n_fwd + p.n_bwd):
                fwd = lane < p.n_fwd
                k = lane if fwd else lane - p.n_fwd
                d0 = -(k + 0.5) * LANE if fwd else (k + 0.5) * LANE
                s = lo + rng.uniform(0, spacing)
                while s < hi:
                    vtype = pick_type(True)
                    d = d0 + rng.normal(0, 0.15)
                    _, base = p.point(s, d)
                    heading = float(wrap_angle(base + (0.0 if fwd else math.pi) + rng.normal(0, math.radians(1.5))))
                    try_add(p, s, d, heading, vtype, True, lane)
                    s += spacing * rng.uniform(0.35, 1.65)
        # the ego: a driving car or van near the centre; enough collaborators around it
        def candidates(ego):
            e = vehicles[ego]
            out = []
            for i, v in enumerate(vehicles):
                if i != ego and v["driving"] and v["type"] in (CAR, VAN):
                    dist = math.hypot(v["x"] - e["x"], v["y"] - e["y"])
                    if 8.0 <= dist <= 50.0:
                        out.append(i)
            return out

        def add_driving_near(cx, cy, r_lo, r_hi, tries):
            for _ in range(tries):
                p = self.pieces[rng.integers(len(self.pieces))]
                lo, hi = p.s_range(POPULATE_RADIUS)
                if hi <= lo:
                    continue
                s = rng.uniform(lo, hi)
                lane = int(rng.integers(p.n_fwd + p.n_bwd))
                fwd = lane < p.n_fwd
                k = lane if fwd else lane - p.n_fwd
                d = (-(k + 0.5) if fwd else (k + 0.5)) * LANE
                xy, base = p.point(s, d)
                dist = math.hypot(xy[0] - cx, xy[1] - cy)
                if not r_lo <= dist <= r_hi:
                    continue
                heading = float(wrap_angle(base + (0.0 if fwd else math.pi)))
                if try_add(p, s, d, heading, CAR if rng.random() < 0.8 else VAN, True, lane):
                    return True
            return False

        def pick_ego():
            near = [i for i, v in enumerate(vehicles) if v["driving"] and v["type"] in (CAR, VAN)
                    and math.hypot(v["x"], v["y"]) <= 15.0]
            if near:
                return near[rng.integers(len(near))]
            return None

        ego = pick_ego()
        while ego is None:
            if not add_driving_near(0.0, 0.0, 0.0, 15.0, 200):
                raise NoRoom(f"seed {self.seed} (variant {self.variant}): no room for an ego vehicle")
            ego = pick_ego()
        for _ in range(8):
            if len(candidates(ego)) >= 4:
                break
            add_driving_near(vehicles[ego]["x"], vehicles[ego]["y"], 10.0, 45.0, 200)
        # at least 15 vehicles within 60 m of the ego
        ex, ey = vehicles[ego]["x"], vehicles[ego]["y"]
        for _ in range(30):
            if sum(math.hypot(v["x"] - ex, v["y"] - ey) <= 60.0 for v in vehicles) >= 15:
                break
            add_driving_near(ex, ey, 5.0, 58.0, 100)
        # at most 40 vehicles within 60 m of the ego: thin out (parked first), keeping the ego
        # and enough collaborators
        ex, ey = vehicles[ego]["x"], vehicles[ego]["y"]
        close = [i for i, v in enumerate(vehicles) if math.hypot(v["x"] - ex, v["y"] - ey) <= 60.0]
        if len(close) > 40:
            cand = set(candidates(ego)[:6])
            removable = [i for i in close if i != ego and i not in cand]
            removable.sort(key=lambda i: (vehicles[i]["driving"], rng.random()))
            drop = set(removable[:len(close) - 40])
            keep = [i for i in range(len(vehicles)) if i not in drop]
            ego = keep.index(ego)
            vehicles = [vehicles[i] for i in keep]
        # to the world frame
        for v in vehicles:
            w = self.to_world(np.array([v["x"], v["y"]]))
            v["x"], v["y"] = float(w[0]), float(w[1])
            v["yaw"] = float(wrap_angle(v["yaw"] + self.rotation))
        self.vehicles = vehicles
        self.ego = ego
        rows = []
        for i, v in enumerate(vehicles):
            rows += vehicle_parts(v, i)
        self.vehicle_boxes = Boxes.from_list(rows)

    def _junction_clear(self, piece, xy):
        """A point (town-local) clear of every other road group's asphalt (grown by 3 m)."""
        q = np.asarray(xy, dtype=np.float64)[None]
        for p in self.pieces:
            if p.group == piece.group:
                continue
            s, d, inside = p.sd(q, pad=p.sidewalk + 3.0)
            if inside[0] and -p.wr - p.sidewalk - 3.0 <= d[0] <= p.wl + p.sidewalk + 3.0:
                return False
        return True

    def boxes(self):
        """Every box of the town: static ones, then the vehicles' (owner = vehicle index)."""
        return self.static.concat(self.vehicle_boxes)

    def footprints(self):
        """Vehicles' footprints (world): centres [n, 2], half sizes [n, 2], yaws [n]."""
        v = self.vehicles
        return (np.array([[a["x"], a["y"]] for a in v]), np.array([[a["length"] / 2, a["width"] / 2] for a in v]),
                np.array([a["yaw"] for a in v]))
