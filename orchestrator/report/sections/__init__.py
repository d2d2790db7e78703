"""The report's sections, one module each: `render(data, out)` -> its markdown lines."""
