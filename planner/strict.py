"""Strict pydantic models: the one base and field types of the cell schema and the API's request bodies.

A strict model refuses unknown fields, does not coerce (a number must be a JSON number, a
string a string; an integer is accepted where a float is expected), is frozen, and every
float in it is finite.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

MAX_PIXEL = 1e5  # |u|, |v| of any pixel coordinate a cell names [px]

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PixelCoord = Annotated[float, Field(ge=-MAX_PIXEL, le=MAX_PIXEL)]
Pixel = Annotated[list[PixelCoord], Field(min_length=2, max_length=2)]  # a pixel a cell names, |u|, |v| <= MAX_PIXEL
MeasuredPixel = Annotated[list[Finite], Field(min_length=2, max_length=2)]  # a measured [u, v]: any finite pair (outside the image is the controller's to judge)


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)
