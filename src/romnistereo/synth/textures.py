"""Appearance of the synthetic scenes: solid textures, materials, lighting and the sky.

Every colour here is a function of the 3-D surface point and its normal (objects) or of the ray direction alone
(the sky at infinity), never of the viewing camera: two cameras that see one surface point get one colour, so the
rendered images agree with the geometric ground truth exactly, up to each camera's pixel footprint.

Textures are band-limited rather than point-sampled noise. A material's luminance is a sum of random plane waves
(two octaves above its base frequency) plus a finer octave of hashed value noise (non-periodic); a hashed cell mosaic
(patches with ~1 px soft edges) and warped stripes are mixed in per material, and a low-frequency chroma field blends
the material's two palette colours. Each component fades out where its period falls under ~3-4 pixels. The
footprint that decides this is that of a virtual camera at the rig centre (``distance * pixel_angle /
cos(incidence)``), a function of the point alone, so the fade keeps photo-consistency; the real cameras sit within
0.6 m of the centre and see nearly the same footprint. At scale 1 the pixels are 4x smaller, so the finer octaves
survive there: images at different scales show the same surfaces with different detail.

Units: points in metres (rig frame: x right, y down, z forward); colours linear in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

#: Seed of the fixed wave bank: it belongs to the generator version, not to a scene (bump GENERATOR_VERSION if changed).
BANK_SEED = 0x5EED_2024
#: Luminance waves (2 octaves of spatial frequency, nu in [1, 4] times the material's base frequency).
NUM_LUMA_WAVES = 8
#: Octaves spanned by the luminance waves.
LUMA_OCTAVES = 2.0
#: Weight of the (unit-variance) coarse luminance waves against the value-noise octaves.
WAVE_AMPLITUDE = 0.7
#: The finest luminance octave(s) as hashed value noise (non-periodic): lattice cells per base period.
VALUE_LATTICE = (8.0,)
#: Amplitude of each value-noise octave ((value - 0.5) has a std of ~0.17).
VALUE_AMPLITUDE = 3.5
#: A value-noise octave fades in between cells of VALUE_FADE_PX and twice that.
VALUE_FADE_PX = 2.0
#: Low-frequency chroma waves (nu in [0.35, 1]) that blend a material's two palette colours.
NUM_CHROMA_WAVES = 3
#: A wave is kept fully at >= 2 * FADE_START_PX pixels per period and removed at <= FADE_START_PX.
FADE_START_PX = 3.0
#: Grazing-angle floor of the footprint's foreshortening term (so far ground does not blur to nothing).
MIN_INCIDENCE_COS = 0.12

_IDENTITY9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Material:
    """A solid texture with its palette (all lengths in metres, colours linear RGB in [0, 1]).

    Attributes:
        color_a, color_b: the palette's two colours; a low-frequency chroma field and the mosaic blend them.
        frequency: base spatial frequency (cycles/m) of the lowest luminance wave; waves go up to 8x that.
        contrast: amplitude of the luminance modulation (0 = flat).
        mosaic: weight of a hashed cell mosaic (patches of random shade), 0..1.
        cell_size: edge of the mosaic's cubic cells (m).
        stripes: weight of stripes along the texture frame's y axis, 0..1.
        stripe_period: period of the stripes (m).
        frame: row-major 3x3 rotation from the rig frame to the texture frame (aligns tiles/stripes with a face).
        offset: translation (m) added after the rotation, decorrelating objects that share the wave bank.
    """

    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    frequency: float = 1.0
    contrast: float = 0.5
    mosaic: float = 0.0
    cell_size: float = 1.0
    stripes: float = 0.0
    stripe_period: float = 1.0
    frame: tuple[float, ...] = _IDENTITY9
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Lighting:
    """View-independent Lambertian lighting: a directional light plus a sky/ground hemispherical ambient.

    Attributes:
        sun_direction: unit vector (rig frame) from a surface towards the light.
        sun_color: radiance of the directional light per channel.
        ambient_sky: ambient radiance received by an upward-facing surface (normal -y).
        ambient_ground: ambient radiance received by a downward-facing surface (normal +y).
    """

    sun_direction: tuple[float, float, float] = (0.0, -1.0, 0.0)
    sun_color: tuple[float, float, float] = (0.6, 0.6, 0.6)
    ambient_sky: tuple[float, float, float] = (0.45, 0.45, 0.45)
    ambient_ground: tuple[float, float, float] = (0.35, 0.35, 0.35)


@dataclass(frozen=True)
class Sky:
    """Colour of rays that hit nothing (at infinity, inverse depth 0), a function of the direction only.

    Attributes:
        zenith, horizon, ground: colours straight up, at the horizon and below it.
        glow_color, glow_power: halo around ``Lighting.sun_direction`` (``max(0, cos)**power``).
        cloud_color, clouds: colour and cover (0..1) of low-frequency clouds.
        cloud_scale: angular frequency of the clouds (cycles per radian, roughly).
    """

    zenith: tuple[float, float, float] = (0.25, 0.45, 0.85)
    horizon: tuple[float, float, float] = (0.75, 0.85, 0.95)
    ground: tuple[float, float, float] = (0.3, 0.3, 0.3)
    glow_color: tuple[float, float, float] = (1.0, 0.95, 0.8)
    glow_power: float = 48.0
    cloud_color: tuple[float, float, float] = (0.95, 0.95, 0.97)
    clouds: float = 0.2
    cloud_scale: float = 1.5


@dataclass(frozen=True)
class WaveBank:
    """The fixed set of random plane waves shared by every material.

    Attributes:
        vectors: [K, 3] wave vectors ``2 pi nu_k u_k`` (rad per metre at base frequency 1) for unit ``u_k``.
        phases: [K] phases (rad).
        amplitudes: [K] amplitudes; the luma and chroma groups each sum to unit variance.
        inv_nu: [K] ``1 / nu_k``: the wave's period in units of the base period.
        num_luma: the first ``num_luma`` waves are luminance, the rest chroma.
    """

    vectors: torch.Tensor
    phases: torch.Tensor
    amplitudes: torch.Tensor
    inv_nu: torch.Tensor
    num_luma: int

    @classmethod
    def create(cls, dtype: torch.dtype = torch.float32) -> "WaveBank":
        """The bank for :data:`BANK_SEED` (identical on every call and machine: NumPy's PCG64 stream)."""
        rng = np.random.default_rng(BANK_SEED)
        k = NUM_LUMA_WAVES + NUM_CHROMA_WAVES
        dirs = rng.normal(size=(k, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        # Log-spaced frequencies with jitter, so no two waves are commensurate (no visible periodicity).
        luma_nu = 2.0 ** (np.linspace(0.0, LUMA_OCTAVES, NUM_LUMA_WAVES) + rng.uniform(-0.1, 0.1, NUM_LUMA_WAVES))
        chroma_nu = 2.0 ** rng.uniform(-1.5, 0.0, NUM_CHROMA_WAVES)
        nu = np.concatenate([luma_nu, chroma_nu])
        # Pink-ish spectrum: coarse waves carry more energy, fine ones still give matchable detail.
        amp = nu**-0.3
        luma, chroma = amp[:NUM_LUMA_WAVES], amp[NUM_LUMA_WAVES:]
        luma /= math.sqrt(float((luma**2).sum()) / 2.0)  # a sum of sines with these amplitudes has unit variance
        chroma /= math.sqrt(float((chroma**2).sum()) / 2.0)
        amp = np.concatenate([luma, chroma])
        return cls(
            vectors=torch.tensor(dirs * (2.0 * math.pi * nu[:, None]), dtype=dtype),
            phases=torch.tensor(rng.uniform(0.0, 2.0 * math.pi, k), dtype=dtype),
            amplitudes=torch.tensor(amp, dtype=dtype),
            inv_nu=torch.tensor(1.0 / nu, dtype=dtype),
            num_luma=NUM_LUMA_WAVES,
        )

    def waves(self, qx: torch.Tensor, qy: torch.Tensor, qz: torch.Tensor, base_periods_px: torch.Tensor | None
              ) -> torch.Tensor:
        """Band-limited, amplitude-weighted waves ``a_k fade_k sin(q . w_k + phi_k)``.

        Args:
            qx, qy, qz: [N] texture-frame coordinates already multiplied by the base frequency (cycles).
            base_periods_px: [N] the base period in pixels of the footprint (``1 / (f * footprint)``); None: no fade.

        Returns:
            [N, K] float: sum the first ``num_luma`` columns for luminance, the rest for chroma.
        """
        v = self.vectors
        # Elementwise products rather than a matmul: BLAS may change its summation order with the thread count,
        # and the renderer must be bit-identical whatever the number of threads or workers.
        arg = torch.addcmul(self.phases, qx[:, None], v[:, 0])
        arg.addcmul_(qy[:, None], v[:, 1]).addcmul_(qz[:, None], v[:, 2])
        out = arg.sin_()
        if base_periods_px is None:
            return out.mul_(self.amplitudes)
        # period_px_k = base_periods_px / nu_k; the amplitude fades in between FADE_START_PX and twice that:
        # a_k * clamp(period_px_k / FADE_START_PX - 1, 0, 1), folded into one linear map and two clamps.
        amp = self.amplitudes
        fade = torch.addcmul(-amp, base_periods_px[:, None], self.inv_nu * amp * (1.0 / FADE_START_PX))
        fade.clamp_(min=0.0)
        torch.minimum(fade, amp, out=fade)
        return out.mul_(fade)


#: Columns of :attr:`MaterialTable.packed`.
_COLS = {"frame": slice(0, 9), "offset": slice(9, 12), "frequency": 12, "contrast": 13, "mosaic": 14,
         "cell_size": 15, "stripes": 16, "stripe_period": 17, "color_a": slice(18, 21), "color_b": slice(21, 24)}
_NUM_COLS = 24


@dataclass(frozen=True)
class MaterialTable:
    """The materials of one scene packed into one [M, 24] table (row = material id), gathered once per sample.

    Columns: frame (9, row-major), offset (3, m), frequency (cycles/m), contrast, mosaic, cell_size (m), stripes,
    stripe_period (m), color_a (3), color_b (3).
    """

    packed: torch.Tensor

    @classmethod
    def from_materials(cls, materials: list[Material] | tuple[Material, ...], dtype: torch.dtype) -> "MaterialTable":
        rows = [[*m.frame, *m.offset, m.frequency, m.contrast, m.mosaic, m.cell_size, m.stripes, m.stripe_period,
                 *m.color_a, *m.color_b] for m in materials]
        return cls(torch.tensor(rows, dtype=dtype).reshape(-1, _NUM_COLS))

    def gather(self, ids: torch.Tensor) -> torch.Tensor:
        """[24, N] the parameters of materials ``ids`` [N], one contiguous row per parameter."""
        # Gathering columns of the transposed table is one copy (rows then a transpose would be two).
        return self.packed.T.contiguous().index_select(1, ids)


def _fract(x: torch.Tensor) -> torch.Tensor:
    return x - torch.floor(x)


def _axis_hash(i: torch.Tensor) -> torch.Tensor:
    """[0, 1) hash of integer-valued floats (Hoskins' hash11), applied per axis before the corner hash."""
    p = _fract(i * 0.1031)
    p.mul_(p + 33.33)
    return _fract(p.mul_(p + p))


def _corner_hash(px: torch.Tensor, py: torch.Tensor, pz: torch.Tensor) -> torch.Tensor:
    """A float hash of lattice corners in [0, 1) from per-axis hashes (Hoskins' hash13 form).

    Plain float multiply/add/floor: exactly rounded, so vectorised and scalar code paths agree bit for bit (unlike
    ``sin``), and several times cheaper than 64-bit integer mixing in torch's CPU kernels.
    """
    d = (pz + 31.32).mul_(px).addcmul_(py + 31.32, py).addcmul_(px + 31.32, pz)  # p . p.zyx + 31.32 sum(p)
    return _fract((px + py).add_(d, alpha=2.0).mul_(pz + d))


def cell_noise(ux: torch.Tensor, uy: torch.Tensor, uz: torch.Tensor, sharpness: torch.Tensor) -> torch.Tensor:
    """Hashed value noise on the unit lattice with sharpened interpolation: soft-edged mosaic patches.

    Args:
        ux, uy, uz: [N] lattice coordinates (cells of size 1; keep them below ~1e5 for float32 hashing).
        sharpness: [N] >= 1; 1 gives smooth value noise, larger values flat cells whose value ramps over a band
            ``1/sharpness`` wide at each border (about one pixel: edge anti-aliasing).

    Returns:
        [N] values in [0, 1].
    """
    weights, axis = [], []
    for u in (ux, uy, uz):
        base = torch.floor(u)
        w = (u - base).sub_(0.5).mul_(sharpness).add_(0.5).clamp_(0.0, 1.0)
        weights.append(w * w * (3.0 - 2.0 * w))
        axis.append((_axis_hash(base), _axis_hash(base + 1.0)))
    wx, wy, wz = weights
    (x0, x1), (y0, y1), (z0, z1) = axis

    def lerp(p: torch.Tensor, q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return (q - p).mul_(t).add_(p)

    lo = lerp(lerp(_corner_hash(x0, y0, z0), _corner_hash(x1, y0, z0), wx),
              lerp(_corner_hash(x0, y1, z0), _corner_hash(x1, y1, z0), wx), wy)
    hi = lerp(lerp(_corner_hash(x0, y0, z1), _corner_hash(x1, y0, z1), wx),
              lerp(_corner_hash(x0, y1, z1), _corner_hash(x1, y1, z1), wx), wy)
    return lerp(lo, hi, wz)


@dataclass
class Appearance:
    """Everything needed to colour hit points of one scene: materials, lighting, sky and the wave bank.

    Attributes:
        table: the scene's materials (index = primitive id).
        lighting: the scene's light.
        sky: colour for rays that hit nothing; None renders them black.
        pixel_angle: angular size (rad) of one pixel of the rendered cameras, for the band limit.
        bank: the shared wave bank.
    """

    table: MaterialTable
    lighting: Lighting
    sky: Sky | None
    pixel_angle: float
    bank: WaveBank = field(default_factory=WaveBank.create)

    def albedo(self, points: torch.Tensor, normals: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """Diffuse reflectance of surface points.

        Args:
            points: [N, 3] hit points (m, rig frame).
            normals: [N, 3] unit surface normals.
            ids: [N] long material ids (>= 0).

        Returns:
            [N, 3] RGB in [0, 1].
        """
        par = self.table.gather(ids)  # [24, N]
        x, y, z = points.T.contiguous()
        nx, ny, nz = normals.T.contiguous()
        dist = torch.sqrt(x * x + y * y + z * z).clamp_min_(1e-6)
        cos_inc = (nx * x + ny * y + nz * z).abs_().div_(dist).clamp_min_(MIN_INCIDENCE_COS)
        footprint = dist.mul_(self.pixel_angle).div_(cos_inc)  # m per pixel, seen from the rig centre
        r, off = par[_COLS["frame"]], par[_COLS["offset"]]
        q = [(x * r[3 * j]).addcmul_(y, r[3 * j + 1]).addcmul_(z, r[3 * j + 2]).add_(off[j]) for j in range(3)]
        freq = par[_COLS["frequency"]]
        qf = [c * freq for c in q]  # in base periods
        base_px = (freq * footprint).reciprocal_()  # the base period in pixels
        waves = self.bank.waves(qf[0], qf[1], qf[2], base_px)
        luma = waves[:, : self.bank.num_luma].sum(-1).mul_(WAVE_AMPLITUDE)
        mix = waves[:, self.bank.num_luma :].sum(-1).mul_(0.3).add_(0.5)

        # Hashed value noise, evaluated in one batch: the fine luminance octaves (lattices of 1/VALUE_LATTICE[o]
        # base periods, smooth interpolation) and the mosaic (cells of cell_size, sharp interpolation).
        parts: list[tuple[torch.Tensor, torch.Tensor, list[torch.Tensor], torch.Tensor, str]] = []
        for o, cells in enumerate(VALUE_LATTICE):
            cell_px = base_px / cells
            sel = (cell_px > VALUE_FADE_PX).nonzero().squeeze(1)
            if sel.numel():
                fade = (cell_px.index_select(0, sel) / VALUE_FADE_PX - 1.0).clamp_(0.0, 1.0)
                u = [qf[j].index_select(0, sel).mul_(cells).add_(17.31 * (o + 1)) for j in range(3)]
                parts.append((sel, fade.mul_(VALUE_AMPLITUDE), u, torch.ones_like(fade), "luma"))
        mosaic_w = par[_COLS["mosaic"]]
        cell = par[_COLS["cell_size"]]
        cell_px = cell / footprint
        sel = ((mosaic_w > 0) & (cell_px > 3.0)).nonzero().squeeze(1)
        if sel.numel():
            cpx = cell_px.index_select(0, sel)
            # Cells under ~3 px fade out; the edge band is about one pixel wide (sharpness = cell size in px).
            fade = ((cpx - 3.0) / 3.0).clamp_(0.0, 1.0).mul_(mosaic_w.index_select(0, sel))
            inv_cell = cell.index_select(0, sel).reciprocal_()
            u = [q[j].index_select(0, sel).mul_(inv_cell) for j in range(3)]
            parts.append((sel, fade, u, cpx.clamp(1.0, 24.0), "mosaic"))
        if parts:
            value = cell_noise(*(torch.cat([pt[2][j] for pt in parts]) for j in range(3)),
                               torch.cat([pt[3] for pt in parts])).sub_(0.5)
            start = 0
            for sel, fade, _, _, role in parts:
                v = value[start:start + sel.numel()].mul(fade)
                start += sel.numel()
                if role == "luma":
                    luma.index_add_(0, sel, v)
                else:
                    mix.index_add_(0, sel, v * 0.9)
                    luma.index_add_(0, sel, v.mul_(2.0))
        # Luminance modulation in the log domain: symmetric and never clipped to black.
        log_shade = par[_COLS["contrast"]] * luma * 0.4
        stripes_w = par[_COLS["stripes"]]
        sel = (stripes_w > 0).nonzero().squeeze(1)
        if sel.numel():
            period = par[_COLS["stripe_period"]].index_select(0, sel)
            period_px = period / footprint.index_select(0, sel)
            fade = ((period_px - 4.0) / 4.0).clamp_(0.0, 1.0).mul_(stripes_w.index_select(0, sel))
            # Stripes along texture y, warped by the luminance field; sharpened to near-square but ~1 px soft.
            phase = q[1].index_select(0, sel).div_(period).add_(luma.index_select(0, sel), alpha=0.15)
            wave = phase.mul_(2.0 * math.pi).sin_().mul_((period_px / math.pi).clamp_(1.0, 6.0)).clamp_(-1.0, 1.0)
            log_shade.index_add_(0, sel, wave.mul_(fade).mul_(0.3))
        mix.clamp_(0.0, 1.0)
        shade = log_shade.exp_()
        ca, cb = par[_COLS["color_a"]], par[_COLS["color_b"]]
        rgb = [(ca[c] + (cb[c] - ca[c]) * mix).mul_(shade) for c in range(3)]
        return torch.stack(rgb, dim=-1).clamp_(0.0, 1.0)

    def irradiance(self, normals: torch.Tensor) -> torch.Tensor:
        """[N, 3] light received by surfaces with unit normals [N, 3] (no shadows: identical for every camera)."""
        lt = self.lighting
        dtype = normals.dtype
        up = (0.5 - 0.5 * normals[:, 1:2]).clamp_(0.0, 1.0)  # 1 for an upward normal (-y), 0 downward
        sky_amb = torch.tensor(lt.ambient_sky, dtype=dtype)
        ground_amb = torch.tensor(lt.ambient_ground, dtype=dtype)
        sun = torch.tensor(lt.sun_direction, dtype=dtype)
        lambert = (normals * sun).sum(-1, keepdim=True).clamp_(min=0.0)
        return ground_amb + (sky_amb - ground_amb) * up + torch.tensor(lt.sun_color, dtype=dtype) * lambert

    def sky_color(self, dirs: torch.Tensor) -> torch.Tensor:
        """[N, 3] colour of rays [N, 3] (unit) that hit nothing; black without a sky."""
        if self.sky is None or dirs.shape[0] == 0:
            return torch.zeros_like(dirs)
        s = self.sky
        dtype = dirs.dtype
        elev = (-dirs[:, 1:2]).clamp(-1.0, 1.0)  # sin(elevation); y points down
        up = elev.clamp(min=0.0).sqrt()
        zen, hor, gnd = (torch.tensor(c, dtype=dtype) for c in (s.zenith, s.horizon, s.ground))
        colour = torch.where(elev >= 0, hor + (zen - hor) * up, hor + (gnd - hor) * (-elev).clamp(max=0.3) / 0.3)
        if s.clouds > 0:
            dx, dy, dz = (dirs.T * s.cloud_scale).contiguous()
            waves = self.bank.waves(dx, dy, dz, None)
            field_ = waves[:, : self.bank.num_luma].sum(-1, keepdim=True)
            cover = ((field_ * 0.35 + s.clouds - 0.5) * 2.0).clamp(0.0, 1.0) * (elev * 8.0).clamp(0.0, 1.0)
            colour = colour + (torch.tensor(s.cloud_color, dtype=dtype) - colour) * cover
        sun = torch.tensor(self.lighting.sun_direction, dtype=dtype)
        glow = (dirs * sun).sum(-1, keepdim=True).clamp(min=0.0) ** s.glow_power
        return (colour + torch.tensor(s.glow_color, dtype=dtype) * glow).clamp(0.0, 1.0)

    def shade(self, points: torch.Tensor, normals: torch.Tensor, dirs: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """Final colour of samples: lit albedo where ``ids >= 0``, the sky colour of ``dirs`` elsewhere.

        Args:
            points: [N, 3] hit points (m); ignored where ``ids < 0``.
            normals: [N, 3] unit normals; ignored where ``ids < 0``.
            dirs: [N, 3] unit ray directions (used for the sky).
            ids: [N] long primitive/material ids, -1 for no hit.

        Returns:
            [N, 3] RGB in [0, 1].
        """
        out = torch.empty_like(dirs)
        hit = ids >= 0
        hit_idx = hit.nonzero().squeeze(1)
        miss_idx = (~hit).nonzero().squeeze(1)
        if hit_idx.numel():
            n = normals.index_select(0, hit_idx)
            colour = self.albedo(points.index_select(0, hit_idx), n, ids.index_select(0, hit_idx))
            out.index_copy_(0, hit_idx, colour.mul_(self.irradiance(n)).clamp_(0.0, 1.0))
        if miss_idx.numel():
            out.index_copy_(0, miss_idx, self.sky_color(dirs.index_select(0, miss_idx)))
        return out
