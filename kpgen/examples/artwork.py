"""Procedural print art for the example objects: labels, lids and box faces.

Drawn with numpy and OpenCV only (smooth noise, blobs, polygons, irregular stripes, text,
small print, barcodes, matrix codes), laid out in distinct panels so that keypoints are
rich and distinctive rather than repetitive. Images are RGB uint8 (H, W, 3); every function
draws with the ``numpy.random.Generator`` it is given.
"""

import cv2
import numpy as np

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
)
_SYLLABLES = (
    "ka", "lo", "mi", "ne", "ru", "ta", "so", "vi", "den", "mar", "tel", "pri",
    "ost", "ul", "ber", "gan", "chi", "fo", "zen", "qua", "bri", "sal", "ton", "e",
)
_AA = cv2.LINE_AA

# ----------------------------------------------------------------------------------------
# drawing primitives: all draw in place on RGB uint8 (H, W, 3) images, rect = (x, y, w, h) px
# ----------------------------------------------------------------------------------------


def colour(rng: np.random.Generator, sat=(0.5, 1.0), val=(0.4, 1.0)) -> tuple[int, int, int]:
    """A random RGB colour as a tuple of three ints in 0..255."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]])
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
    return tuple(int(c) for c in rgb)


def _smooth_noise(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """Value noise, float32 (h, w) in about [0, 1], with about `cells` features along the longer side."""
    gh = max(2, round(cells * h / max(h, w))) + 1
    gw = max(2, round(cells * w / max(h, w))) + 1
    grid = rng.random((gh, gw), dtype=np.float32)
    return np.clip(cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)


def noise_fill(rng: np.random.Generator, h: int, w: int, colour, amount: float = 0.35) -> np.ndarray:
    """A colour modulated by multi-octave noise (paper, print, metal), uint8 (h, w, 3)."""
    lum = sum(_smooth_noise(rng, h, w, c) * a for c, a in ((4, 0.5), (16, 0.3), (64, 0.2)))
    tint = np.stack([_smooth_noise(rng, h, w, 8) for _ in range(3)], axis=-1)
    img = np.asarray(colour, np.float32) * (1 + amount * (lum[..., None] - 0.5))
    img = img + 40 * amount * (tint - 0.5)
    return np.clip(img, 0, 255).astype(np.uint8)


def paste(img: np.ndarray, patch: np.ndarray, x: int, y: int) -> None:
    """Copy `patch` (h, w, 3) into `img` with its top-left corner at (x, y)."""
    img[y : y + patch.shape[0], x : x + patch.shape[1]] = patch


def _words(rng: np.random.Generator, n: int) -> str:
    """`n` pseudo-words separated by spaces (non-repeating small print)."""
    return " ".join(
        "".join(rng.choice(_SYLLABLES, size=rng.integers(1, 4))) for _ in range(n)
    )


def _fit_text(img, text, rect, colour, font=cv2.FONT_HERSHEY_DUPLEX, weight=0.08, centre=True):
    """Draw `text` as large as fits in `rect`; `weight` is stroke thickness over text height."""
    x, y, w, h = rect
    (tw, th), base = cv2.getTextSize(text, font, 1.0, 1)
    scale = min(w / tw, h / (th + base))
    thick = max(1, round(weight * th * scale))
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    scale *= min(1.0, w / tw, h / (th + base))  # the heavier stroke widens the text
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    ox = x + (w - tw) // 2 if centre else x
    oy = y + (h + th - base) // 2
    cv2.putText(img, text, (ox, oy), font, scale, colour, thick, _AA)


def _small_print(img, rng, rect, colour, line_px: int = 11) -> None:
    """Lines of random small print filling `rect`, `line_px` px apart."""
    x, y, w, h = rect
    scale = line_px / 30.0
    for yy in range(y + line_px, y + h, line_px + 2):
        line = _words(rng, 12)
        while cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > w and " " in line:
            line = line.rsplit(" ", 1)[0]
        cv2.putText(img, line, (x, yy), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, _AA)


def _nutrition_table(img, rng, rect, colour) -> None:
    """A boxed nutrition table with ruled rows and random values."""
    x, y, w, h = rect
    cv2.rectangle(img, (x, y), (x + w, y + h), colour, 2)
    _fit_text(img, "NUTRITION  per 100 g", (x + 6, y + 4, w - 12, h // 9), colour,
              cv2.FONT_HERSHEY_DUPLEX, centre=False)
    names = ("Energy", "Fat", " - saturates", "Carbohydrate", " - sugars", "Fibre", "Protein",
             "Salt")
    row = (h - h // 9 - 8) / len(names)
    scale = row / 32.0
    for i, name in enumerate(names):
        yy = int(y + h // 9 + 8 + i * row)
        cv2.line(img, (x, yy), (x + w, yy), colour, 1, _AA)
        value = f"{rng.integers(20, 1600)} kJ" if i == 0 else f"{rng.uniform(0, 40):.1f} g"
        cv2.putText(img, name, (x + 6, int(yy + row * 0.75)), cv2.FONT_HERSHEY_SIMPLEX,
                    scale, colour, 1, _AA)
        tw = cv2.getTextSize(value, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
        cv2.putText(img, value, (x + w - tw - 6, int(yy + row * 0.75)),
                    cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, _AA)


def _barcode(img, rng, rect) -> None:
    """An EAN-13-like barcode (white quiet zone, random bars, digits below) in `rect`."""
    x, y, w, h = rect
    cv2.rectangle(img, (x, y), (x + w, y + h), (250, 250, 250), -1)
    guard = [1, 0, 1]
    middle = [0, 1, 0, 1, 0]
    left = rng.integers(0, 2, 42).tolist()
    right = rng.integers(0, 2, 42).tolist()
    bits = guard + left + middle + right + guard  # 95 modules
    module = (w - 16) / len(bits)
    digits_h = h // 5
    long_bars = set(range(3)) | set(range(45, 50)) | set(range(92, 95))
    for i, b in enumerate(bits):
        if b:
            x0 = round(x + 8 + i * module)
            x1 = round(x + 8 + (i + 1) * module) - 1
            y1 = y + h - 4 if i in long_bars else y + h - digits_h
            cv2.rectangle(img, (x0, y + 4), (x1, y1), (10, 10, 10), -1)
    digits = "".join(str(d) for d in rng.integers(0, 10, 13))
    _fit_text(img, digits, (x + 4, y + h - digits_h, w - 8, digits_h - 2), (10, 10, 10),
              cv2.FONT_HERSHEY_SIMPLEX, weight=0.06)


def _matrix_code(img, rng, rect, cells: int = 14) -> None:
    """A data-matrix-like square code: solid L finder, dotted clock track, random cells."""
    x, y, side, _ = rect
    cell = side // (cells + 2)
    cv2.rectangle(img, (x, y), (x + cell * (cells + 2), y + cell * (cells + 2)), (250, 250, 250), -1)
    bits = rng.integers(0, 2, (cells, cells))
    bits[:, 0] = 1
    bits[-1, :] = 1
    bits[0, :] = np.arange(cells) % 2 == 0
    bits[:, -1] = np.arange(cells) % 2 == 1
    for r, c in zip(*np.nonzero(bits)):
        x0, y0 = x + (c + 1) * cell, y + (r + 1) * cell
        cv2.rectangle(img, (x0, y0), (x0 + cell - 1, y0 + cell - 1), (15, 15, 15), -1)


def _star(img, centre, r_out, r_in, points, colour, angle=0.0) -> None:
    """A filled star polygon (a price or 'new' badge)."""
    a = angle + np.pi * np.arange(2 * points) / points
    r = np.where(np.arange(2 * points) % 2 == 0, r_out, r_in)
    pts = np.stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a)], axis=1)
    cv2.fillPoly(img, [np.round(pts).astype(np.int32)], colour, _AA)


def _badge(img, rng, centre, radius, text) -> None:
    """A star burst with a ring and text, e.g. 'NEW' or '-20%'."""
    _star(img, centre, radius, radius * 0.8, int(rng.integers(9, 16)), colour(rng),
          rng.uniform(0, np.pi))
    cv2.circle(img, centre, int(radius * 0.68), (250, 245, 230), 2, _AA)
    r = int(radius * 0.55)
    _fit_text(img, text, (centre[0] - r, centre[1] - r // 2, 2 * r, r), (30, 20, 20),
              cv2.FONT_HERSHEY_TRIPLEX, weight=0.12)


def _illustration(img, rng, rect, n: int = 40) -> None:
    """A 'picture' panel: shaded fruit-like blobs, leaf polygons and speckles over noise."""
    x0, y0, w, h = rect
    img_full, img = img, noise_fill(rng, h, w, colour(rng, val=(0.5, 0.9)), 0.6)
    for _ in range(n):
        cx, cy = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        kind = rng.integers(0, 3)
        col = colour(rng)
        if kind == 0:  # shaded blob with a highlight
            ax = int(rng.uniform(0.03, 0.12) * min(w, h) + 3)
            ay = int(ax * rng.uniform(0.6, 1.0))
            ang = rng.uniform(0, 180)
            dark = tuple(int(c * 0.55) for c in col)
            cv2.ellipse(img, (cx, cy), (ax, ay), ang, 0, 360, dark, -1, _AA)
            cv2.ellipse(img, (cx - ax // 8, cy - ay // 8), (ax * 7 // 8, ay * 7 // 8), ang,
                        0, 360, col, -1, _AA)
            cv2.circle(img, (cx - ax // 3, cy - ay // 3), max(1, ax // 5), (250, 250, 240), -1, _AA)
        elif kind == 1:  # leaf or shard: an irregular polygon
            k = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = rng.uniform(0.02, 0.1, k) * min(w, h) + 4
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], axis=1)
            cv2.fillPoly(img, [np.round(pts).astype(np.int32)], col, _AA)
            cv2.polylines(img, [np.round(pts).astype(np.int32)], True, (20, 30, 20), 1, _AA)
        else:  # cluster of seeds
            for _ in range(int(rng.integers(4, 12))):
                px = int(cx + rng.normal(0, 0.03 * w))
                py = int(cy + rng.normal(0, 0.03 * h))
                cv2.circle(img, (px, py), int(rng.integers(2, 6)), col, -1, _AA)
    paste(img_full, img, x0, y0)


def _stripes(img, rng, rect, vertical: bool = False) -> None:
    """Bands of random widths and colours across `rect` (irregular, not periodic)."""
    x, y, w, h = rect
    length = w if vertical else h
    pos = 0
    while pos < length:
        step = int(rng.integers(3, max(4, length // 4)))
        col = colour(rng)
        if vertical:
            cv2.rectangle(img, (x + pos, y), (min(x + w, x + pos + step) - 1, y + h - 1), col, -1)
        else:
            cv2.rectangle(img, (x, y + pos), (x + w - 1, min(y + h, y + pos + step) - 1), col, -1)
        pos += step


def _wavy_band(img, rng, rect, colour) -> None:
    """A filled band whose upper edge is a random smooth wave."""
    x, y, w, h = rect
    edge = y + h * (0.2 + 0.6 * _smooth_noise(rng, 1, w, 6)[0])
    pts = [(x + i, int(edge[i])) for i in range(0, w, 4)] + [(x + w - 1, y + h), (x, y + h)]
    cv2.fillPoly(img, [np.array(pts, np.int32)], colour, _AA)


def _vertical_text(img, rng, rect, colour, text) -> None:
    """`text` written bottom-to-top with small print beside it, drawn into `rect` of `img`."""
    x, y, w, h = rect
    rot = np.ascontiguousarray(np.rot90(img[y : y + h, x : x + w], k=-1))  # (w, h): text runs along h
    _fit_text(rot, text, (8, 4, h - 16, w // 2 - 4), colour, cv2.FONT_HERSHEY_TRIPLEX)
    _small_print(rot, rng, (8, w // 2, h - 16, w // 2 - 6), (40, 40, 40), line_px=10)
    img[y : y + h, x : x + w] = np.rot90(rot, k=1)


# ----------------------------------------------------------------------------------------
# textures
# ----------------------------------------------------------------------------------------


def can_label(rng, w: int, h: int) -> np.ndarray:
    """The can's wrap-around label, uint8 (h, w, 3); x runs around the can, y top to bottom."""
    ink, paper = colour(rng, val=(0.2, 0.5)), colour(rng, sat=(0.1, 0.4), val=(0.85, 1.0))
    img = noise_fill(rng, h, w, paper, 0.3)
    band = h // 9
    _stripes(img, rng, (0, 0, w, band))
    _stripes(img, rng, (0, h - band, w, band))
    # panel 1: brand
    p = int(0.32 * w)
    _wavy_band(img, rng, (0, band, p, h - 2 * band), colour(rng, val=(0.6, 0.9)))
    _fit_text(img, "RIVERTON", (10, band + 20, p - 20, h // 6), ink, cv2.FONT_HERSHEY_TRIPLEX, 0.12)
    _fit_text(img, "Tomato Soup", (20, band + 40 + h // 6, p - 40, h // 9), ink,
              cv2.FONT_HERSHEY_SCRIPT_COMPLEX, 0.1)
    _fit_text(img, "CONDENSED  -  SINCE 1921", (20, band + 50 + h // 6 + h // 9, p - 40, h // 24),
              ink, cv2.FONT_HERSHEY_SIMPLEX)
    _badge(img, rng, (p // 4, h - band - h // 6), h // 9, "NEW")
    _fit_text(img, "400 g", (p // 2, h - band - h // 5, p // 2 - 20, h // 10), ink,
              cv2.FONT_HERSHEY_DUPLEX, 0.1)
    # panel 2: picture
    q = int(0.58 * w)
    _illustration(img, rng, (p, band + 8, q - p, h - 2 * band - 16))
    cv2.rectangle(img, (p, band + 8), (q, h - band - 8), ink, 3)
    # panel 3: nutrition and ingredients
    r = int(0.82 * w)
    _nutrition_table(img, rng, (q + 12, band + 12, r - q - 24, (h - 2 * band) // 2), ink)
    _small_print(img, rng, (q + 12, band + 24 + (h - 2 * band) // 2, r - q - 24,
                            (h - 2 * band) // 2 - 36), ink)
    # panel 4: codes and address
    _barcode(img, rng, (r + 10, band + 16, w - r - 20, (h - 2 * band) // 3))
    side = (w - r) // 2
    _matrix_code(img, rng, (r + 10, band + 30 + (h - 2 * band) // 3, side, side))
    _star(img, (r + side + (w - r - side) // 2, band + 30 + (h - 2 * band) // 3 + side // 2),
          side // 3, side // 6, 5, colour(rng), rng.uniform(0, np.pi))
    _small_print(img, rng, (r + 10, h - band - (h - 2 * band) // 4, w - r - 20,
                            (h - 2 * band) // 4 - 8), ink, line_px=10)
    return img


def can_lid(rng, size: int, top: bool) -> np.ndarray:
    """A metal lid seen from outside, uint8 (size, size, 3); the lid fills the inscribed circle."""
    img = noise_fill(rng, size, size, (182, 184, 190), 0.25)
    c, r = size // 2, size // 2 - 2
    for k, shade in ((1.0, 120), (0.93, 215), (0.88, 150), (0.6, 170)):
        cv2.circle(img, (c, c), int(r * k), (shade, shade, shade + 6), 3, _AA)
    ink = (30, 30, 60)
    if top:  # ring pull, embossed word, printed lot code
        cv2.ellipse(img, (c, c - r // 4), (r // 4, r // 2), 0, 0, 360, (120, 122, 128), -1, _AA)
        cv2.ellipse(img, (c, c - r // 4), (r // 6, r // 3), 0, 0, 360, (205, 207, 212), -1, _AA)
        cv2.circle(img, (c, c + r // 6), r // 12, (100, 100, 105), -1, _AA)
        _fit_text(img, "OPEN", (c - r // 3, c + r // 3, 2 * r // 3, r // 8), (90, 90, 95))
        _fit_text(img, "RECYCLE ME", (c - r // 2, c + r // 2, r, r // 10), (110, 110, 116))
    else:  # inkjet dates, codes and a maker's mark
        _fit_text(img, f"BB {rng.integers(1, 29):02d}/{rng.integers(1, 13):02d}/2027",
                  (c - r // 2, c - r // 2, r, r // 7), ink, cv2.FONT_HERSHEY_SIMPLEX)
        _fit_text(img, f"L{rng.integers(1000, 9999)} {rng.integers(0, 24):02d}:{rng.integers(0, 60):02d}",
                  (c - r // 2, c - r // 3, r, r // 8), ink, cv2.FONT_HERSHEY_SIMPLEX)
        _matrix_code(img, rng, (c - r // 5, c - r // 8, 2 * r // 5, 2 * r // 5), cells=10)
        _star(img, (c - r // 2 + 10, c + r // 2 - 10), r // 8, r // 16, 6, (140, 40, 40))
    _small_print(img, rng, (c - r // 2, c + int(r * 0.62), r, r // 6), (70, 70, 80), line_px=9)
    mask = np.zeros((size, size), np.uint8)
    cv2.circle(mask, (c, c), r, 255, -1)
    img[mask == 0] = (150, 150, 155)
    return img


def box_face(rng, name: str, w: int, h: int, style) -> np.ndarray:
    """One face of the tea box in its natural orientation, uint8 (h, w, 3); image top = face up."""
    ink, paper, accent = style
    img = noise_fill(rng, h, w, paper, 0.3)
    if name == "front":
        _illustration(img, rng, (w // 2, h // 5, w // 2 - 12, h - h // 5 - 12), n=50)
        _stripes(img, rng, (0, 0, w, h // 7))
        _fit_text(img, "HIGHLAND", (16, h // 7 + 10, w // 2 - 24, h // 6), ink,
                  cv2.FONT_HERSHEY_TRIPLEX, 0.14)
        _fit_text(img, "Earl Grey", (16, h // 7 + 20 + h // 6, w // 2 - 24, h // 8), accent,
                  cv2.FONT_HERSHEY_SCRIPT_COMPLEX, 0.1)
        _fit_text(img, "BLACK TEA WITH BERGAMOT", (16, h // 2 + 10, w // 2 - 24, h // 18), ink,
                  cv2.FONT_HERSHEY_SIMPLEX)
        _badge(img, rng, (w // 8, h - h // 5), h // 7, "-20%")
        _fit_text(img, "20 BAGS 40 g", (w // 4, h - h // 6, w // 4 - 8, h // 12), ink)
    elif name == "back":
        _nutrition_table(img, rng, (16, 16, w // 3, h // 2), ink)
        _small_print(img, rng, (w // 3 + 36, 16, w - w // 3 - 52, h // 2), ink)
        _barcode(img, rng, (16, h // 2 + 30, w // 3, h // 3))
        _matrix_code(img, rng, (w // 3 + 36, h // 2 + 30, h // 3, h // 3))
        _illustration(img, rng, (w // 3 + 56 + h // 3, h // 2 + 30, w - w // 3 - 72 - h // 3, h // 3), 20)
        _fit_text(img, "Brew 3-5 min at 95 C", (16, h - 34, w // 2, 24), accent)
    elif name in ("left", "right"):
        text = "HIGHLAND TEA CO." if name == "left" else "EARL GREY  20 BAGS"
        _badge(img, rng, (w // 2, h // 8), w // 4, "BIO")
        _vertical_text(img, rng, (0, h // 4, w, h - h // 4 - h // 6), ink, text)
        _stripes(img, rng, (0, h - h // 6, w, h // 6), vertical=True)
    elif name == "top":
        _wavy_band(img, rng, (0, h // 3, w, h - h // 3), accent)
        _fit_text(img, "HIGHLAND", (12, 8, w // 2, h // 3), ink, cv2.FONT_HERSHEY_TRIPLEX, 0.12)
        cv2.rectangle(img, (w // 2 + 20, 12), (w - 16, h // 2), ink, 2, _AA)
        _fit_text(img, "PUSH TO OPEN", (w // 2 + 30, 18, w // 2 - 56, h // 2 - 12), ink)
        _small_print(img, rng, (12, h // 2 + 12, w // 2, h // 2 - 16), (30, 30, 30), line_px=10)
    else:  # bottom
        _barcode(img, rng, (12, 12, w // 3, h - 24))
        _small_print(img, rng, (w // 3 + 30, 12, w // 3, h - 24), ink, line_px=10)
        _matrix_code(img, rng, (2 * w // 3 + 40, 16, h - 40, h - 40), cells=12)
        _fit_text(img, f"L{rng.integers(10000, 99999)}", (w - 120, h - 40, 108, 28), ink)
    return img
