/* The colour models of kernels/colour.py, VW rows at a time: (Y, c1, c2) to linear RGB.
 *
 * One function per model; the build names the set's model as COLOUR_TO_RGB and passes the
 * constants that function reads (ColourModel.defines in kernels/colour.py).
 */
#ifndef MLVQ_COLOUR_H
#define MLVQ_COLOUR_H

#include "simd.h"

typedef struct { floatV r, g, b; } rgbV;

#ifdef KR_CR
/* ycbcr: zero-centred BT.601 on linear values */
inline rgbV ycbcr_to_rgb(floatV y, floatV cb, floatV cr)
{
    rgbV o;
    o.r = y + KR_CR * cr;
    o.g = y - KG_CB * cb - KG_CR * cr;
    o.b = y + KB_CB * cb;
    return o;
}
#endif

#ifdef YUV_V_MIN
/* yuv: Y and chromaticity u', v' through CIE XYZ; v' <= YUV_V_MIN or Y <= 0 is black */
inline rgbV yuv_to_rgb(floatV y, floatV up, floatV vp)
{
    const intV ok = (vp > YUV_V_MIN) & (y > 0.0f);
    const floatV q = select((floatV)(0.0f), y / (4.0f * vp), ok);
    const floatV X = 9.0f * up * q;
    const floatV Y = select((floatV)(0.0f), y, ok);
    const floatV Z = (12.0f - 3.0f * up - 20.0f * vp) * q;
    rgbV o;
    o.r = XYZ_R0 * X + XYZ_R1 * Y + XYZ_R2 * Z;
    o.g = XYZ_G0 * X + XYZ_G1 * Y + XYZ_G2 * Z;
    o.b = XYZ_B0 * X + XYZ_B1 * Y + XYZ_B2 * Z;
    return o;
}
#endif

/* the sRGB curves (kernels/colour.py srgb_encode, srgb_decode), unclipped */
inline floatV srgb_encode(floatV x)
{
    return select(1.055f * pow(x, 1.0f / 2.4f) - 0.055f, 12.92f * x, x <= 0.0031308f);
}

inline floatV srgb_decode(floatV x)
{
    return select(pow((fmax(x, 0.0f) + 0.055f) / 1.055f, 2.4f), x / 12.92f, x <= 0.04045f);
}

/* what the decode applies to its final RGB: OUTPUT_SRGB sRGB-decodes it */
inline floatV output_transfer(floatV x)
{
#if OUTPUT_SRGB
    return srgb_decode(x);
#else
    return x;
#endif
}

#ifdef BT_YCC_Y
/* btfbase_ycbcr(_unit): BTFbase's studio-swing BT.601 YCbCr */
inline rgbV btfbase_ycbcr_to_rgb(floatV y, floatV cb, floatV cr)
{
    rgbV o;
    o.r = y * BT_YCC_Y + cr * BT_YCC_CR_R + BT_YCC_OFFSET_R;
    o.g = y * BT_YCC_Y + cb * BT_YCC_CB_G + cr * BT_YCC_CR_G + BT_YCC_OFFSET_G;
    o.b = y * BT_YCC_Y + cb * BT_YCC_CB_B + BT_YCC_OFFSET_B;
    return o;
}
#endif

#ifdef MANTIUK_A
/* btfbase_logluv(_unit): Mantiuk's luma and 410 u'v' to XYZ (divided by BT_XYZ_DIVISOR), its
 * matrix to RGB, clamped at 0 and sRGB-encoded per node, as BTFbase's LogLuv2Rgb */
inline rgbV btfbase_logluv_to_rgb(floatV l, floatV up, floatV vp)
{
    const floatV mid = MANTIUK_B * pow(fmax(l + MANTIUK_C, 0.0f), MANTIUK_D);
    const floatV Y = select(select(MANTIUK_E * exp(MANTIUK_F * l), mid, l < MANTIUK_L2),
                            MANTIUK_A * l, l < MANTIUK_L1);
    const intV ok = vp > 0.0f;
    const floatV sv = select((floatV)(1.0f), vp, ok);
    const floatV X = select((floatV)(0.0f), 2.25f * up / sv * Y, ok);
    const floatV Z = select((floatV)(0.0f), Y * (1230.0f / sv - 5.0f) - X / 3.0f, ok);
    const floatV x = X / BT_XYZ_DIVISOR, y = Y / BT_XYZ_DIVISOR, z = Z / BT_XYZ_DIVISOR;
    rgbV o;
    o.r = srgb_encode(fmax(x * BT_XYZ_R0 + y * BT_XYZ_R1 + z * BT_XYZ_R2, 0.0f));
    o.g = srgb_encode(fmax(x * BT_XYZ_G0 + y * BT_XYZ_G1 + z * BT_XYZ_G2, 0.0f));
    o.b = srgb_encode(fmax(x * BT_XYZ_B0 + y * BT_XYZ_B1 + z * BT_XYZ_B2, 0.0f));
    return o;
}
#endif

/* the set's model, clamped at 0 as the specification's decode is */
inline rgbV to_rgb(floatV y, floatV c1, floatV c2)
{
    rgbV o = COLOUR_TO_RGB(y, c1, c2);
    o.r = fmax(o.r, 0.0f);
    o.g = fmax(o.g, 0.0f);
    o.b = fmax(o.b, 0.0f);
    return o;
}

#endif
