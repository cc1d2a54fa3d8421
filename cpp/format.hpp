// Numbers in error messages, written as Python would write them.
#pragma once

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>

namespace pe_ddpg {

// The shortest of %.1g ... %.17g that reads back as the same double: 0.5, 1e+300, nan.
inline std::string number_text(double value) {
  if (std::isnan(value)) return "nan";
  if (std::isinf(value)) return value > 0 ? "inf" : "-inf";
  char text[32];
  for (int precision = 1; precision <= 17; ++precision) {
    std::snprintf(text, sizeof text, "%.*g", precision, value);
    if (std::strtod(text, nullptr) == value) break;
  }
  return text;
}

}  // namespace pe_ddpg
