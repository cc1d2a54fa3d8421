// Python bindings: translate numpy arrays to and from the engine, nothing more.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cfloat>
#include <cmath>
#include <cstdint>
#include <memory>
#include <random>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "memory_lock.hpp"
#include "precise_wait.hpp"
#include "replay_buffer.hpp"

namespace py = pybind11;

namespace {

using pe_ddpg::PrioritizedSampler;
using pe_ddpg::RankSampler;
using pe_ddpg::ReplayBuffer;
using pe_ddpg::Snapshot;
using pe_ddpg::SnapshotArrays;
using pe_ddpg::TransitionFields;
using pe_ddpg::UniformSampler;
using Shape = std::vector<py::ssize_t>;

// ---------------------------------------------------------------- messages

std::string type_name(py::handle obj) { return Py_TYPE(obj.ptr())->tp_name; }

std::string shape_text(const Shape& shape) {
  std::string text = "(";
  for (std::size_t i = 0; i < shape.size(); ++i) text += (i ? ", " : "") + std::to_string(shape[i]);
  return text + (shape.size() == 1 ? ",)" : ")");
}

Shape shape_of(const py::array& array) { return Shape(array.shape(), array.shape() + array.ndim()); }

Shape prepend(py::ssize_t rows, const Shape& shape) {
  Shape out{rows};
  out.insert(out.end(), shape.begin(), shape.end());
  return out;
}

std::size_t element_count(const Shape& shape) {
  std::size_t count = 1;
  for (const auto dim : shape) count = pe_ddpg::saturating_multiply(count, static_cast<std::size_t>(dim));
  return count;
}

// ---------------------------------------------------------------- argument types

// An argument handed over as Python gave it, for the function to check and to name in its own message: pybind11's
// own casters would accept 1.5 or True as an int, or reject a bad value with a generic message about the whole
// call. `name` is the Python type the signature shows (in help(), IDEs and the API reference); the function's
// checks make it true.
struct Unconverted {
  py::handle obj;
};
struct IntArg : Unconverted {
  static constexpr auto name = py::detail::const_name("int");
};
struct SeedArg : Unconverted {
  static constexpr auto name = py::detail::const_name("int | None");
};
struct ShapeArg : Unconverted {
  static constexpr auto name = py::detail::const_name("int | collections.abc.Sequence[int]");
};
struct ArrayArg : Unconverted {
  static constexpr auto name = py::detail::const_name("numpy.typing.ArrayLike");
};
struct OptionalArrayArg : Unconverted {
  static constexpr auto name = py::detail::const_name("numpy.typing.ArrayLike | None");
};

// A float argument, converted exactly as pybind11 converts a double (so the same values are accepted and refused),
// shown as `float`, the annotation that also admits an int.
struct Real {
  double value;
};

}  // namespace

namespace pybind11::detail {

template <class T>
struct type_caster<T, enable_if_t<std::is_base_of<Unconverted, T>::value>> {
  PYBIND11_TYPE_CASTER(T, T::name);
  bool load(handle src, bool /*convert*/) {
    value.obj = src;
    return true;
  }
};

template <>
struct type_caster<Real> {
  PYBIND11_TYPE_CASTER(Real, const_name("float"));
  bool load(handle src, bool convert) {
    make_caster<double> inner;
    if (!inner.load(src, convert)) return false;
    value.value = cast_op<double>(inner);
    return true;
  }
};

}  // namespace pybind11::detail

namespace {

// ---------------------------------------------------------------- scalars

// An integer argument (Python int or numpy integer, not bool) >= minimum.
std::int64_t integer_argument(py::handle obj, const std::string& name, std::int64_t minimum) {
  if (PyBool_Check(obj.ptr()) || !PyIndex_Check(obj.ptr()))
    throw py::type_error(name + " must be an integer, got " + type_name(obj));
  const auto index = py::reinterpret_steal<py::object>(PyNumber_Index(obj.ptr()));
  if (!index) throw py::error_already_set();
  int overflow = 0;
  const long long value = PyLong_AsLongLongAndOverflow(index.ptr(), &overflow);
  if (overflow > 0) throw py::value_error(name + " is too large: " + std::string(py::str(index)));
  if (overflow < 0 || value < minimum)
    throw py::value_error(name + " must be at least " + std::to_string(minimum) + ", got " + std::string(py::str(index)));
  return value;
}

// An int, or a tuple or list of ints, each >= 1; () means a scalar.
Shape shape_argument(py::handle obj, const std::string& name) {
  if (PyIndex_Check(obj.ptr()) && !PyBool_Check(obj.ptr())) return {integer_argument(obj, name, 1)};
  if (!py::isinstance<py::tuple>(obj) && !py::isinstance<py::list>(obj))
    throw py::type_error(name + " must be an int or a tuple of ints, got " + type_name(obj));
  Shape shape;
  for (const auto item : obj) shape.push_back(integer_argument(item, name + " entries", 1));
  return shape;
}

std::uint64_t seed_argument(py::handle obj) {
  if (obj.is_none()) {
    std::random_device device;
    return (static_cast<std::uint64_t>(device()) << 32) ^ device();
  }
  if (PyBool_Check(obj.ptr()) || !PyIndex_Check(obj.ptr()))
    throw py::type_error("seed must be an integer or None, got " + type_name(obj));
  const auto index = py::reinterpret_steal<py::object>(PyNumber_Index(obj.ptr()));
  const unsigned long long value = PyLong_AsUnsignedLongLong(index.ptr());
  if (PyErr_Occurred()) {
    PyErr_Clear();
    throw py::value_error("seed must be in [0, 2**64), got " + std::string(py::str(index)));
  }
  return value;
}

// ---------------------------------------------------------------- arrays

// obj as an array, or TypeError naming the field.
py::array readable_array(py::handle obj, const char* field) {
  py::array array = py::array::ensure(obj);
  if (!array) throw py::type_error(std::string(field) + ": expected numbers or an array of them, got " + type_name(obj));
  return array;
}

void require_kind(const py::array& array, const char* field, const std::string& kinds, const char* what) {
  if (array.size() > 0 && kinds.find(array.dtype().kind()) == std::string::npos)
    throw py::type_error(std::string(field) + ": expected " + what + ", got an array of dtype " +
                         std::string(py::str(array.dtype())));
}

template <class T>
bool is_ready(py::handle obj) {
  if (!py::isinstance<py::array_t<T>>(obj)) return false;
  const auto flags = py::reinterpret_borrow<py::array>(obj).flags();
  return (flags & py::array::c_style) && (flags & py::detail::npy_api::NPY_ARRAY_ALIGNED_);
}

template <class T>
py::array_t<T> cast_array(const py::array& array, const char* field) {
  auto cast = py::array_t<T, py::array::c_style | py::array::forcecast>::ensure(array);
  if (!cast) throw py::type_error(std::string(field) + ": cannot be converted to " + std::string(py::str(py::dtype::of<T>())));
  return cast;
}

// A C-contiguous float32 array. Other real dtypes are converted through
// float64, so that a value beyond float32's range is reported by name instead
// of silently becoming inf.
py::array_t<float> float32_array(py::handle obj, const char* field) {
  if (is_ready<float>(obj)) return py::reinterpret_borrow<py::array_t<float>>(obj);
  const py::array array = readable_array(obj, field);
  require_kind(array, field, "biuf", "real numbers");
  const auto wide = cast_array<double>(array, field);
  py::array_t<float> narrow(shape_of(wide));
  const double* from = wide.data();
  float* to = narrow.mutable_data();
  for (py::ssize_t i = 0; i < wide.size(); ++i) {
    if (std::isfinite(from[i]) && std::fabs(from[i]) > FLT_MAX)
      throw py::value_error(std::string(field) + ": " + pe_ddpg::number_text(from[i]) + " is beyond float32's range");
    to[i] = static_cast<float>(from[i]);
  }
  return narrow;
}

py::array_t<double> float64_array(py::handle obj, const char* field) {
  if (is_ready<double>(obj)) return py::reinterpret_borrow<py::array_t<double>>(obj);
  const py::array array = readable_array(obj, field);
  require_kind(array, field, "biuf", "real numbers");
  return cast_array<double>(array, field);
}

// Integers as int64; unsigned values past int64 are reported, not wrapped.
py::array_t<std::int64_t> int64_array(py::handle obj, const char* field) {
  if (is_ready<std::int64_t>(obj)) return py::reinterpret_borrow<py::array_t<std::int64_t>>(obj);
  const py::array array = readable_array(obj, field);
  require_kind(array, field, "iu", "integers");
  if (array.dtype().kind() == 'u' && array.itemsize() == 8) {
    const auto wide = cast_array<std::uint64_t>(array, field);
    for (py::ssize_t i = 0; i < wide.size(); ++i)
      if (wide.data()[i] > static_cast<std::uint64_t>(INT64_MAX))
        throw py::index_error(std::string(field) + "[" + std::to_string(i) + "] = " + std::to_string(wide.data()[i]) +
                              " is out of range");
  }
  return cast_array<std::int64_t>(array, field);
}

// Whether array's shape is expected, after a leading dimension of `rows` when
// rows >= 0. Allocates nothing: it runs for every field of every add().
bool has_shape(const py::array& array, const Shape& expected, py::ssize_t rows) {
  const py::ssize_t lead = rows >= 0 ? 1 : 0;
  if (array.ndim() != static_cast<py::ssize_t>(expected.size()) + lead) return false;
  if (rows >= 0 && array.shape(0) != rows) return false;
  for (std::size_t i = 0; i < expected.size(); ++i)
    if (array.shape(static_cast<py::ssize_t>(i) + lead) != expected[i]) return false;
  return true;
}

void require_shape(const py::array& array, const Shape& expected, const char* field, py::ssize_t rows = -1,
                   const char* note = "") {
  if (!has_shape(array, expected, rows))
    throw py::value_error(std::string(field) + ": expected shape " + shape_text(rows >= 0 ? prepend(rows, expected) : expected) +
                          note + ", got " + shape_text(shape_of(array)));
}

py::array_t<std::int64_t> vector_argument(py::handle obj, const char* field) {
  auto array = int64_array(obj, field);
  if (array.ndim() != 1)
    throw py::value_error(std::string(field) + ": expected a 1-D array, got shape " + shape_text(shape_of(array)));
  return array;
}

// ---------------------------------------------------------------- buffers

struct Batch {
  py::array_t<float> obs, act, reward, next_obs, terminated, steps, weights;
  py::array_t<std::int64_t> indices, generations;
};

// The engine plus the shapes it flattens away.
template <class Sampler>
struct Buffer {
  template <class... SamplerArgs>
  Buffer(std::size_t capacity, Shape obs, Shape act, std::uint64_t seed, SamplerArgs... args)
      : obs_shape(std::move(obs)),
        act_shape(std::move(act)),
        core(capacity, element_count(obs_shape), element_count(act_shape), seed, args...) {}

  Shape obs_shape;
  Shape act_shape;
  ReplayBuffer<Sampler> core;
};

// A Python float, int or bool (numpy's float64 is a float) as a float32, or
// false when obj is none of these. The scalar fields of add() come this way,
// without building an array.
bool real_scalar(py::handle obj, const char* field, float& out) {
  PyObject* object = obj.ptr();
  double value;
  if (PyFloat_Check(object)) {
    value = PyFloat_AS_DOUBLE(object);
  } else if (PyLong_Check(object)) {  // bool included
    value = PyLong_AsDouble(object);
    if (value == -1.0 && PyErr_Occurred()) {
      PyErr_Clear();
      throw py::value_error(std::string(field) + ": " + std::string(py::str(obj)) + " is beyond float32's range");
    }
  } else {
    return false;
  }
  if (std::isfinite(value) && std::fabs(value) > FLT_MAX)
    throw py::value_error(std::string(field) + ": " + pe_ddpg::number_text(value) + " is beyond float32's range");
  out = static_cast<float>(value);
  return true;
}

// One field of add() or extend(), converted to float32.
class FloatField {
 public:
  // A field with the given shape after `rows` leading rows (rows = -1: no leading dimension).
  FloatField(py::handle obj, const char* field, const Shape& shape, py::ssize_t rows, const char* note = "") {
    if (rows < 0 && shape.empty() && real_scalar(obj, field, scalar_)) {
      data_ = &scalar_;
      return;
    }
    array_ = float32_array(obj, field);
    require_shape(array_, shape, field, rows, note);
    data_ = array_.data();
  }

  // A leading dimension of any length, which the other fields then follow.
  FloatField(py::handle obj, const char* field, const Shape& shape) : array_(float32_array(obj, field)) {
    if (array_.ndim() < 1) throw py::value_error(std::string(field) + ": extend expects a leading batch dimension");
    require_shape(array_, shape, field, array_.shape(0));
    data_ = array_.data();
  }

  // data() may point into this object (a scalar field): it must stay in place.
  FloatField(const FloatField&) = delete;
  FloatField& operator=(const FloatField&) = delete;

  const float* data() const { return data_; }
  py::ssize_t rows() const { return array_.shape(0); }

 private:
  py::array_t<float> array_;
  float scalar_ = 0.0f;
  const float* data_ = nullptr;
};

// The fields of a call to add (one transition, no leading dimension) or extend
// (a leading dimension, taken from obs), checked against the buffer's shapes.
// steps may be None: one step for every transition.
template <class Sampler>
struct TransitionInput {
  // add()
  TransitionInput(const Buffer<Sampler>& buffer, py::handle obs_in, py::handle act_in, py::handle reward_in,
                  py::handle next_obs_in, py::handle terminated_in, py::handle steps_in)
      : obs(obs_in, "obs", buffer.obs_shape, -1),
        act(act_in, "act", buffer.act_shape, -1),
        reward(reward_in, "reward", {}, -1),
        next_obs(next_obs_in, "next_obs", buffer.obs_shape, -1),
        terminated(terminated_in, "terminated", {}, -1),
        steps(steps_field(steps_in, -1, "")),
        rows(1) {}

  // extend()
  TransitionInput(const Buffer<Sampler>& buffer, py::handle obs_in, py::handle act_in, py::handle reward_in,
                  py::handle next_obs_in, py::handle terminated_in, py::handle steps_in, const char* note)
      : obs(obs_in, "obs", buffer.obs_shape),
        act(act_in, "act", buffer.act_shape, obs.rows(), note),
        reward(reward_in, "reward", {}, obs.rows(), note),
        next_obs(next_obs_in, "next_obs", buffer.obs_shape, obs.rows(), note),
        terminated(terminated_in, "terminated", {}, obs.rows(), note),
        steps(steps_field(steps_in, obs.rows(), note)),
        rows(obs.rows()) {}

  TransitionFields<const float> fields() const {
    return {obs.data(), act.data(), reward.data(), next_obs.data(), terminated.data(),
            steps ? steps->data() : nullptr};
  }

  // The step counts as float32, after checking them as doubles, so that the message shows the value given.
  // None: no field (1 for every row).
  static std::unique_ptr<FloatField> steps_field(py::handle obj, py::ssize_t rows, const char* note) {
    if (obj.is_none()) return nullptr;
    const auto counts = float64_array(obj, "steps");
    const double* count = counts.data();
    constexpr auto most = static_cast<double>(pe_ddpg::TransitionStore::kMaxSteps);
    for (py::ssize_t i = 0; i < counts.size(); ++i)
      if (!(count[i] >= 1.0 && count[i] <= most && std::floor(count[i]) == count[i]))
        throw py::value_error("steps: row " + std::to_string(i) + " is " + pe_ddpg::number_text(count[i]) +
                              ", expected a whole number from 1 to " +
                              std::to_string(pe_ddpg::TransitionStore::kMaxSteps));
    return std::make_unique<FloatField>(obj, "steps", Shape{}, rows, note);
  }

  FloatField obs, act, reward, next_obs, terminated;
  std::unique_ptr<FloatField> steps;
  py::ssize_t rows;
};

template <class Sampler>
py::int_ add(Buffer<Sampler>& self, ArrayArg obs, ArrayArg act, ArrayArg reward, ArrayArg next_obs,
             ArrayArg terminated, OptionalArrayArg steps) {
  const TransitionInput<Sampler> in(self, obs.obj, act.obj, reward.obj, next_obs.obj, terminated.obj, steps.obj);
  std::int64_t slot = 0;
  self.core.extend(in.fields(), 1, &slot);
  return py::int_(slot);
}

template <class Sampler>
py::array_t<std::int64_t> extend(Buffer<Sampler>& self, ArrayArg obs, ArrayArg act, ArrayArg reward,
                                 ArrayArg next_obs, ArrayArg terminated, OptionalArrayArg steps) {
  const TransitionInput<Sampler> in(self, obs.obj, act.obj, reward.obj, next_obs.obj, terminated.obj, steps.obj,
                                    " (one row per row of obs)");
  py::array_t<std::int64_t> slots(in.rows);
  std::int64_t* out = slots.mutable_data();
  {
    py::gil_scoped_release release;
    self.core.extend(in.fields(), static_cast<std::size_t>(in.rows), out);
  }
  return slots;
}

// A batch of n fresh arrays, filled by draw(out, weights, indices, generations) with the GIL released.
template <class Sampler, class Draw>
Batch fresh_batch(const Buffer<Sampler>& self, py::ssize_t n, Draw&& draw) {
  py::array_t<float> obs(prepend(n, self.obs_shape)), act(prepend(n, self.act_shape)), reward(n),
      next_obs(prepend(n, self.obs_shape)), terminated(n), steps(n), weights(n);
  py::array_t<std::int64_t> indices(n), generations(n);
  const TransitionFields<float> out{obs.mutable_data(),      act.mutable_data(),        reward.mutable_data(),
                                    next_obs.mutable_data(), terminated.mutable_data(), steps.mutable_data()};
  float* weights_out = weights.mutable_data();
  std::int64_t* indices_out = indices.mutable_data();
  std::int64_t* generations_out = generations.mutable_data();
  {
    py::gil_scoped_release release;
    draw(out, weights_out, indices_out, generations_out);
  }
  return Batch{obs, act, reward, next_obs, terminated, steps, weights, indices, generations};
}

template <class Sampler>
Batch sample(Buffer<Sampler>& self, IntArg batch_size, Real beta_in) {
  const auto n = static_cast<std::size_t>(integer_argument(batch_size.obj, "batch_size", 1));
  const double beta = beta_in.value;
  return fresh_batch(self, static_cast<py::ssize_t>(n), [&](const TransitionFields<float>& out, float* weights,
                                                            std::int64_t* indices, std::int64_t* generations) {
    self.core.sample(n, beta, out, weights, indices, generations);
  });
}

template <class Sampler>
Batch sample_at(Buffer<Sampler>& self, ArrayArg positions_in, Real beta_in) {
  const auto positions = float64_array(positions_in.obj, "positions");
  const double beta = beta_in.value;
  if (positions.ndim() != 1)
    throw py::value_error("positions: expected a 1-D array, got shape " + shape_text(shape_of(positions)));
  const double* at = positions.data();
  const auto n = static_cast<std::size_t>(positions.shape(0));
  return fresh_batch(self, positions.shape(0), [&](const TransitionFields<float>& out, float* weights,
                                                   std::int64_t* indices, std::int64_t* generations) {
    self.core.sample_at(at, n, beta, out, weights, indices, generations);
  });
}

template <class Sampler>
void update_priorities(Buffer<Sampler>& self, ArrayArg indices_in, ArrayArg priorities_in,
                       OptionalArrayArg generations_arg) {
  const py::handle generations_in = generations_arg.obj;
  const auto indices = vector_argument(indices_in.obj, "indices");
  const auto priorities = float64_array(priorities_in.obj, "priorities");
  const Shape expected{indices.shape(0)};
  require_shape(priorities, expected, "priorities", -1, " (one per index)");
  py::array_t<std::int64_t> generations;
  if (!generations_in.is_none()) {
    generations = vector_argument(generations_in, "generations");
    require_shape(generations, expected, "generations", -1, " (one per index)");
  }
  const std::int64_t* slots = indices.data();
  const double* values = priorities.data();
  const std::int64_t* stamps = generations_in.is_none() ? nullptr : generations.data();
  py::gil_scoped_release release;
  self.core.update_priorities(slots, values, stamps, static_cast<std::size_t>(indices.shape(0)));
}

// Which arrays a buffer's state holds besides rows and generations.
struct StateArrays {
  bool priorities;
  bool ranks;
};

// The state for save and pickle, as a dict of plain values and arrays.
template <class Sampler>
py::dict export_state(const Buffer<Sampler>& self, StateArrays kind) {
  const auto width = static_cast<py::ssize_t>(self.core.row_width());
  for (;;) {
    const auto size = static_cast<py::ssize_t>(self.core.size());
    py::array_t<float> rows({size, width});
    py::array_t<std::int64_t> generations(size), steps(size);
    py::array_t<double> priorities(kind.priorities ? size : 0);
    py::array_t<std::int64_t> ranks(kind.ranks ? size : 0);
    Snapshot snapshot;
    const SnapshotArrays to{rows.mutable_data(), generations.mutable_data(), steps.mutable_data(),
                            priorities.mutable_data(), ranks.mutable_data()};
    if (!self.core.export_state(static_cast<std::size_t>(size), to, snapshot)) continue;
    py::dict state;
    state["size"] = snapshot.size;
    state["cursor"] = snapshot.cursor;
    state["max_priority"] = snapshot.max_priority;
    state["rng_state"] = py::make_tuple(snapshot.rng[0], snapshot.rng[1], snapshot.rng[2], snapshot.rng[3]);
    state["rows"] = rows;
    state["generations"] = generations;
    state["steps"] = steps;
    if (kind.priorities) state["priorities"] = priorities;
    if (kind.ranks) state["ranks"] = ranks;
    return state;
  }
}

template <class T>
py::array_t<T> exact_array(const py::dict& state, const char* key, const Shape& shape) {
  if (!state.contains(key)) throw py::value_error(std::string("state: missing '") + key + "'");
  const py::object value = state[key];
  if (!is_ready<T>(value))
    throw py::value_error(std::string("state: '") + key + "' must be a contiguous " +
                          std::string(py::str(py::dtype::of<T>())) + " array");
  auto array = py::reinterpret_borrow<py::array_t<T>>(value);
  require_shape(array, shape, (std::string("state: '") + key + "'").c_str());
  return array;
}

template <class Sampler>
void restore_state(Buffer<Sampler>& self, const py::dict& state, StateArrays kind) {
  for (const char* key : {"size", "cursor", "max_priority", "rng_state"})
    if (!state.contains(key)) throw py::value_error(std::string("state: missing '") + key + "'");
  Snapshot snapshot;
  snapshot.size = static_cast<std::size_t>(integer_argument(state["size"], "state: 'size'", 0));
  snapshot.cursor = static_cast<std::size_t>(integer_argument(state["cursor"], "state: 'cursor'", 0));
  snapshot.max_priority = py::cast<double>(state["max_priority"]);
  const auto rng = py::cast<py::tuple>(state["rng_state"]);
  if (rng.size() != 4) throw py::value_error("state: 'rng_state' must hold 4 integers");
  for (std::size_t i = 0; i < 4; ++i) snapshot.rng[i] = seed_argument(rng[i]);
  const auto size = static_cast<py::ssize_t>(snapshot.size);
  if (snapshot.size > self.core.capacity())
    throw py::value_error("state: size " + std::to_string(snapshot.size) + " exceeds capacity " +
                          std::to_string(self.core.capacity()));
  const auto rows = exact_array<float>(state, "rows", {size, static_cast<py::ssize_t>(self.core.row_width())});
  const auto generations = exact_array<std::int64_t>(state, "generations", {size});
  const auto steps = exact_array<std::int64_t>(state, "steps", {size});
  py::array_t<double> priorities;
  if (kind.priorities) priorities = exact_array<double>(state, "priorities", {size});
  py::array_t<std::int64_t> ranks;
  if (kind.ranks) ranks = exact_array<std::int64_t>(state, "ranks", {size});
  const double* priorities_data = kind.priorities ? priorities.data() : nullptr;
  const std::int64_t* ranks_data = kind.ranks ? ranks.data() : nullptr;
  py::gil_scoped_release release;
  self.core.restore(snapshot, rows.data(), generations.data(), steps.data(), priorities_data, ranks_data);
}

// The given slots (None: every filled one) as an int64 array.
template <class Sampler>
py::array_t<std::int64_t> slots_argument(const Buffer<Sampler>& self, OptionalArrayArg indices_in) {
  if (!indices_in.obj.is_none()) return vector_argument(indices_in.obj, "indices");
  const auto size = static_cast<py::ssize_t>(self.core.size());
  py::array_t<std::int64_t> indices(size);
  for (py::ssize_t i = 0; i < size; ++i) indices.mutable_data()[i] = i;
  return indices;
}

template <class Sampler>
py::array_t<double> priorities(const Buffer<Sampler>& self, OptionalArrayArg indices_in) {
  const auto indices = slots_argument(self, indices_in);
  py::array_t<double> out(indices.shape(0));
  self.core.priorities(indices.data(), static_cast<std::size_t>(indices.shape(0)), out.mutable_data());
  return out;
}

template <class Sampler>
py::array_t<std::int64_t> ranks(const Buffer<Sampler>& self, OptionalArrayArg indices_in) {
  const auto indices = slots_argument(self, indices_in);
  py::array_t<std::int64_t> out(indices.shape(0));
  self.core.ranks(indices.data(), static_cast<std::size_t>(indices.shape(0)), out.mutable_data());
  return out;
}

py::tuple shape_tuple(const Shape& shape) {
  py::tuple out(shape.size());
  for (std::size_t i = 0; i < shape.size(); ++i) out[i] = shape[i];
  return out;
}

// The parts of the buffers' docstrings that differ with the sampler.
struct KindDocs {
  const char* sampling;  // how sample() draws
  const char* beta;      // what beta does to the weights
  const char* update;    // what update_priorities() stores
};

const KindDocs kProportionalDocs{
    "Each draw picks transition i with probability ``P(i) = p_i / sum_k p_k``. The draws are stratified: the "
    "priority mass ``[0, total)`` is cut into ``batch_size`` equal ranges and one transition is drawn from each.",
    "the importance-sampling exponent, in ``[0, 1]``: the weights are ``(N P(i)) ** -beta`` divided by their "
    "largest value over the whole buffer, so each is at most 1; 0 gives weights of exactly 1.",
    "Each slot's priority becomes ``p = (|delta| + eps) ** alpha`` (with ``min_priority`` above 0, "
    "``max(|delta| + eps, min_priority) ** alpha``), from the absolute value of its entry; of duplicate slots, the "
    "last entry wins."};

const KindDocs kRankDocs{
    "Each draw picks transition i with probability ``P(i)`` in proportion to ``rank(i) ** -alpha``, rank 1 the "
    "largest ``|delta|``. The draws are stratified: the rank distribution is cut into ``batch_size`` segments of "
    "equal probability and one transition is drawn from each.",
    "the importance-sampling exponent, in ``[0, 1]``: the weights are ``(N P(i)) ** -beta`` divided by their "
    "largest value over the whole buffer, which is ``(rank(i) / N) ** (alpha * beta)``; 0 gives weights of "
    "exactly 1.",
    "Each slot's key becomes ``|delta|``, the absolute value of its entry, and the slots are ranked again; of "
    "duplicate slots, the last entry wins."};

const KindDocs kUniformDocs{
    "Each draw picks a filled slot uniformly.",
    "checked to be in ``[0, 1]`` and otherwise unused, so that uniform and prioritized buffers run the same "
    "training loop: every weight is 1.",
    "The arguments are checked as a prioritized buffer checks them, then ignored: uniform sampling has no "
    "priorities."};

template <class Sampler>
py::class_<Buffer<Sampler>> bind_common(py::module_& m, const char* name, const char* doc, StateArrays kind,
                                        const KindDocs& docs) {
  using Self = Buffer<Sampler>;
  py::class_<Self> cls(m, name, doc);
  cls.def("add", &add<Sampler>, py::arg("obs"), py::arg("act"), py::arg("reward"), py::arg("next_obs"),
          py::arg("terminated"), py::arg("steps") = py::none(),
          "Store one transition and return its slot.\n\n"
          "The transition goes to the cursor, overwriting the oldest one once the buffer is full. A prioritized "
          "buffer gives it the largest priority so far, so that it is soon sampled.\n\n"
          "Args:\n"
          "    obs: the observation, of shape ``obs_shape``: real numbers, stored as float32.\n"
          "    act: the action, of shape ``act_shape``.\n"
          "    reward: the reward, a real number (for an n-step transition, the discounted sum of its rewards).\n"
          "    next_obs: the observation after the step, of shape ``obs_shape``.\n"
          "    terminated: 1 (or True) where the episode terminated at this step, so that the target does not "
          "bootstrap from ``next_obs``; 0 (or False) otherwise. A time limit is not a termination.\n"
          "    steps: the environment steps ``reward`` sums (k of a k-step return), a whole number from 1 to "
          "``2 ** 16``; None means 1.\n\n"
          "Returns:\n"
          "    int: the slot the transition was stored in, in ``[0, capacity)``.\n\n"
          "Raises:\n"
          "    TypeError: a field that is not real numbers (a string, None, a complex number), naming the field.\n"
          "    ValueError: a field of another shape, a value that is NaN, infinite or beyond float32's range, "
          "``terminated`` other than 0 or 1, or ``steps`` out of range. A rejected call changes nothing.")
      .def("extend", &extend<Sampler>, py::arg("obs"), py::arg("act"), py::arg("reward"), py::arg("next_obs"),
           py::arg("terminated"), py::arg("steps") = py::none(),
           "Store a batch of transitions, in order, and return their slots.\n\n"
           "Every field has a leading dimension of the batch's length n, that of ``obs``. Rows beyond "
           "``capacity`` overwrite the earlier rows of the same call, as if they were added one by one. The GIL "
           "is released while the rows are written.\n\n"
           "Args:\n"
           "    obs: the observations, of shape ``(n, *obs_shape)``: real numbers, stored as float32.\n"
           "    act: the actions, of shape ``(n, *act_shape)``.\n"
           "    reward: the rewards, of shape ``(n,)``.\n"
           "    next_obs: the observations after each step, of shape ``(n, *obs_shape)``.\n"
           "    terminated: 0 or 1 (or bools) per row, of shape ``(n,)``, as in :meth:`add`.\n"
           "    steps: the environment steps each reward sums, of shape ``(n,)``, whole numbers from 1 to "
           "``2 ** 16``; None means 1 for every row.\n\n"
           "Returns:\n"
           "    numpy.ndarray: the n slots (int64), in the order of the rows.\n\n"
           "Raises:\n"
           "    TypeError: a field that is not real numbers, naming it.\n"
           "    ValueError: ``obs`` without a leading dimension, a field whose shape does not follow ``obs``'s, "
           "or a row that :meth:`add` would refuse. Nothing is stored unless every row is valid.")
      .def("sample", &sample<Sampler>, py::arg("batch_size"), py::arg("beta") = 0.4,
           (std::string("Draw ``batch_size`` transitions, with replacement.\n\n") + docs.sampling +
            " The GIL is released while the batch is drawn and copied.\n\n"
            "Args:\n"
            "    batch_size: how many transitions to draw, at least 1 (it may exceed ``len(self)``: draws then "
            "repeat).\n"
            "    beta: " + docs.beta + "\n\n"
            "Returns:\n"
            "    Batch: fresh arrays of ``batch_size`` rows, with the ``indices`` and ``generations`` to pass back "
            "to :meth:`update_priorities`.\n\n"
            "Raises:\n"
            "    TypeError: ``batch_size`` is not an integer (a float, a bool, a string), or ``beta`` is not a "
            "number.\n"
            "    ValueError: ``batch_size`` below 1, ``beta`` outside ``[0, 1]``, an empty buffer, or (prioritized "
            "with ``eps = 0``) every stored priority zero.")
               .c_str())
      .def("update_priorities", &update_priorities<Sampler>, py::arg("indices"), py::arg("priorities"),
           py::arg("generations") = py::none(),
           (std::string("Set the priorities of sampled slots from their TD errors.\n\n") + docs.update +
            "\n\n"
            "Args:\n"
            "    indices: the slots, a 1-D array of integers in ``[0, len(self))`` (a batch's ``indices``).\n"
            "    priorities: the signed TD errors, one real number per index, each finite.\n"
            "    generations: the batch's ``generations``, one per index; an entry whose slot has been "
            "overwritten since it was sampled is skipped, so that the new transition keeps its priority. None "
            "applies every entry.\n\n"
            "Raises:\n"
            "    TypeError: indices or generations that are not integers, or priorities that are not real "
            "numbers.\n"
            "    ValueError: arrays of other shapes or lengths, or a NaN or infinite priority (or, in a "
            "proportional buffer, one whose priority could not be summed).\n"
            "    IndexError: an index outside the filled part of the buffer. A rejected call changes nothing.")
               .c_str())
      .def("__len__", [](const Self& self) { return self.core.size(); },
           "The number of transitions stored, at most ``capacity``.")
      .def_property_readonly("capacity", [](const Self& self) { return self.core.capacity(); },
                             "The most transitions the buffer holds, fixed at construction.")
      .def_property_readonly("obs_shape", [](const Self& self) { return shape_tuple(self.obs_shape); },
                             "The shape of one observation, as a tuple of ints (``()`` for a scalar).")
      .def_property_readonly("act_shape", [](const Self& self) { return shape_tuple(self.act_shape); },
                             "The shape of one action, as a tuple of ints (``()`` for a scalar).")
      .def("_export_state", [kind](const Self& self) { return export_state(self, kind); },
           "The whole state as a dict of plain values and arrays, for save and pickle.")
      .def("_restore_state", [kind](Self& self, const py::dict& state) { restore_state(self, state, kind); },
           py::arg("state"),
           "Replace the whole state with one from _export_state, after checking that this class could have "
           "reached it (ValueError otherwise, changing nothing).");
  return cls;
}

const char* const kSampleAtDoc =
    "The transitions at given positions of the sampling distribution, instead of drawn ones.\n\n"
    "Position u in ``[0, 1)`` selects the transition whose share of the distribution holds it (for a uniform "
    "buffer, slot ``floor(u * len(self))``). Positions ``(k + U_k) / B`` for k below B, with ``U_k`` uniform in "
    "``[0, 1)``, give :meth:`sample`'s stratified draw; several buffers can thus be sampled as one (the replay "
    "shards of pe_ddpg.distributed).\n\n"
    "Args:\n"
    "    positions: a 1-D array of real numbers, each in ``[0, 1)``; an empty one gives an empty batch, even from "
    "an empty buffer.\n"
    "    beta: the importance-sampling exponent, as in :meth:`sample`.\n\n"
    "Returns:\n"
    "    Batch: one row per position, in their order.\n\n"
    "Raises:\n"
    "    TypeError: positions that are not real numbers, or a ``beta`` that is not a number.\n"
    "    ValueError: positions not 1-D or outside ``[0, 1)``, ``beta`` outside ``[0, 1]``, or an empty buffer.";

const char* const kCommonInitArgs =
    "    capacity: the most transitions held, at least 1; once full, each new one overwrites the oldest.\n"
    "    obs_shape: the shape of one observation: an int for a vector, a tuple of ints, or ``()`` for a scalar; "
    "every dimension at least 1.\n"
    "    act_shape: the shape of one action, likewise.\n";

const char* const kSeedArg =
    "    seed: seeds the buffer's random number generator, an integer in ``[0, 2 ** 64)``; None draws one from the "
    "operating system.\n\n";

const char* const kInitRaises =
    "Raises:\n"
    "    TypeError: a capacity, dimension or seed that is not an integer (a float, a bool, a string), or a shape "
    "that is neither an int nor a sequence of them.\n"
    "    ValueError: a capacity or dimension below 1, or a seed outside ``[0, 2 ** 64)``";

const char* const kMemoryRaises =
    "    MemoryError: the buffer needs more memory than there is (the message says how much), checked before "
    "anything is allocated.";

}  // namespace

PYBIND11_MODULE(_core, m) {
  m.doc() = "The C++ replay engine of pe_ddpg. Use the classes re-exported by pe_ddpg.";

  py::register_local_exception_translator([](std::exception_ptr error) {
    try {
      if (error) std::rethrow_exception(error);
    } catch (const pe_ddpg::OutOfMemory& out_of_memory) {
      PyErr_SetString(PyExc_MemoryError, out_of_memory.what());
    }
  });

  // For pe_ddpg.realtime's WallClock. A week is far beyond any control period, and keeps the duration's
  // conversion to the clock's ticks in range.
  m.def(
      "precise_wait",
      [](Real seconds_in, Real spin_in) {
        const double seconds = seconds_in.value, spin = spin_in.value;
        constexpr double longest = 7 * 24 * 3600.0;
        if (std::isnan(seconds) || seconds > longest)
          throw py::value_error("seconds must be a number up to a week, got " +
                                py::repr(py::float_(seconds)).cast<std::string>());
        if (!(spin >= 0.0 && spin <= longest))
          throw py::value_error("spin must be a number of seconds in [0, a week], got " +
                                py::repr(py::float_(spin)).cast<std::string>());
        py::gil_scoped_release release;
        return pe_ddpg::precise_wait(seconds, spin);
      },
      py::arg("seconds"), py::arg("spin"),
      "Wait ``seconds`` from the call, precisely, without the GIL.\n\n"
      "The operating system's sleep alone wakes late (its timer slack and the scheduler's latency), so the wait "
      "sleeps until ``spin`` seconds before the moment, then busy-waits on the steady clock. Another thread runs "
      "meanwhile.\n\n"
      "Args:\n"
      "    seconds: how long to wait, in seconds, at most a week; a value not above 0 returns at once.\n"
      "    spin: how long before the moment the sleep ends and the busy-wait begins, in seconds, in "
      "``[0, a week]``: the most CPU time of one core the wait spends.\n\n"
      "Returns:\n"
      "    float: how many seconds after the moment the wait ended (for a moment already past, how long ago it "
      "was): the lateness the operating system and, on a virtual machine, the hypervisor caused.\n\n"
      "Raises:\n"
      "    TypeError: an argument that is not a number.\n"
      "    ValueError: NaN or more than a week for ``seconds``, or ``spin`` outside ``[0, a week]``.");

  // For pe_ddpg.scheduling's real-time control thread: Python's os module has no mlockall.
  m.def("lock_memory", &pe_ddpg::lock_memory,
        "Lock every page of the process in RAM, now and as it maps more.\n\n"
        "mlockall with ``MCL_CURRENT | MCL_FUTURE``: a real-time control thread then takes no page fault.\n\n"
        "Returns:\n"
        "    int: 0, or the errno that refused it (``ENOSYS`` where the system has no mlockall).");
  m.def("unlock_memory", &pe_ddpg::unlock_memory,
        "Undo :func:`lock_memory` (munlockall).\n\n"
        "Returns:\n"
        "    int: 0, or the errno that refused it.");

  py::class_<Batch>(m, "Batch",
                    "A sampled batch: fresh arrays, owned by the caller, whose leading dimension is the batch size.")
      .def_readonly("obs", &Batch::obs, "The observations, float32, of shape ``(batch_size, *obs_shape)``.")
      .def_readonly("act", &Batch::act, "The actions, float32, of shape ``(batch_size, *act_shape)``.")
      .def_readonly("reward", &Batch::reward,
                    "The rewards, float32, of shape ``(batch_size,)`` (for k-step transitions, each the discounted "
                    "sum of k rewards).")
      .def_readonly("next_obs", &Batch::next_obs,
                    "The observations after each transition, float32, of shape ``(batch_size, *obs_shape)``.")
      .def_readonly("terminated", &Batch::terminated,
                    "1.0 where the episode terminated (the target does not bootstrap), 0.0 elsewhere; float32.")
      .def_readonly("steps", &Batch::steps,
                    "The environment steps each reward sums, k: the bootstrap from ``next_obs`` is discounted by "
                    "``gamma ** k`` (1.0 for one-step transitions; whole numbers, exact in float32).")
      .def_readonly("weights", &Batch::weights,
                    "The importance-sampling weights, float32, each in ``[0, 1]``; all 1.0 for a uniform buffer or "
                    "``beta = 0``.")
      .def_readonly("indices", &Batch::indices,
                    "The slots the transitions came from, int64: pass them to ``update_priorities``.")
      .def_readonly("generations", &Batch::generations,
                    "How many times each sampled slot had been written when it was sampled, int64: pass them to "
                    "``update_priorities`` so that an overwritten slot keeps its new priority.")
      .def("__len__", [](const Batch& batch) { return batch.indices.shape(0); }, "The batch size.")
      .def(
          "__repr__",
          [](const Batch& batch) {
            return "Batch(size=" + std::to_string(batch.indices.shape(0)) + ", obs_shape=" +
                   shape_text(Shape(batch.obs.shape() + 1, batch.obs.shape() + batch.obs.ndim())) + ")";
          },
          "The batch size and the shape of one observation.");

  using Prioritized = Buffer<PrioritizedSampler>;
  bind_common<PrioritizedSampler>(m, "PrioritizedReplayBuffer",
                                  "The engine of proportional prioritized replay; pe_ddpg.PrioritizedReplayBuffer "
                                  "adds saving, loading and pickling.",
                                  StateArrays{true, false}, kProportionalDocs)
      .def(py::init([](IntArg capacity, ShapeArg obs_shape, ShapeArg act_shape, Real alpha, Real eps,
                       Real min_priority, SeedArg seed) {
             return std::make_unique<Prioritized>(
                 static_cast<std::size_t>(integer_argument(capacity.obj, "capacity", 1)),
                 shape_argument(obs_shape.obj, "obs_shape"), shape_argument(act_shape.obj, "act_shape"),
                 seed_argument(seed.obj), alpha.value, eps.value, min_priority.value);
           }),
           py::arg("capacity"), py::arg("obs_shape"), py::arg("act_shape"), py::kw_only(),
           py::arg("alpha") = 0.6, py::arg("eps") = 1e-6, py::arg("min_priority") = 0.0,
           py::arg("seed") = py::none(),
           (std::string("An empty proportional prioritized buffer.\n\nArgs:\n") + kCommonInitArgs +
            "    alpha: the prioritization exponent, a finite number >= 0; 0 samples uniformly.\n"
            "    eps: added to ``|delta|`` so that no priority is zero, a finite number >= 0.\n"
            "    min_priority: 0 for the plain rule ``p = (|delta| + eps) ** alpha``; above 0, LAP's "
            "``p = max(|delta| + eps, min_priority) ** alpha``. A finite number >= 0.\n" +
            kSeedArg + kInitRaises +
            "; a negative or non-finite alpha, eps or min_priority; or an alpha and eps whose new priority, "
            "``(1 + eps) ** alpha``, could not be summed over ``capacity`` slots.\n" + kMemoryRaises)
               .c_str())
      .def_property_readonly("alpha", [](const Prioritized& self) { return self.core.sampler().alpha(); },
                             "The prioritization exponent.")
      .def_property_readonly("eps", [](const Prioritized& self) { return self.core.sampler().eps(); },
                             "What is added to ``|delta|`` before the exponent.")
      .def_property_readonly(
          "min_priority", [](const Prioritized& self) { return self.core.sampler().min_priority(); },
          "0: ``p = (|delta| + eps) ** alpha``; above 0: ``p = max(|delta| + eps, min_priority) ** alpha`` (LAP).")
      .def_property_readonly("max_priority", [](const Prioritized& self) { return self.core.max_priority(); },
                             "The largest ``|delta|`` passed to update_priorities so far, at least 1: a new "
                             "transition's priority is computed from it.")
      .def_property_readonly("total_priority", [](const Prioritized& self) { return self.core.total_priority(); },
                             "The root of the sum tree: the sum of every stored priority.")
      .def_property_readonly(
          "min_stored_priority", [](const Prioritized& self) { return self.core.min_stored_priority(); },
          "The smallest positive stored priority (inf when there is none): what normalizes the weights.")
      // Sampling several shards as one buffer (pe_ddpg.distributed) needs positions in the distribution;
      // the rank-based sampler has no such inverse yet.
      .def("sample_at", &sample_at<PrioritizedSampler>, py::arg("positions"), py::arg("beta") = 0.4,
           kSampleAtDoc)
      .def("priorities", &priorities<PrioritizedSampler>, py::arg("indices") = py::none(),
           "The stored priorities ``p`` of some slots.\n\n"
           "Args:\n"
           "    indices: a 1-D array of slots in ``[0, len(self))``; None means every filled slot, in order.\n\n"
           "Returns:\n"
           "    numpy.ndarray: one float64 priority per slot.\n\n"
           "Raises:\n"
           "    TypeError: indices that are not integers.\n"
           "    ValueError: indices that are not 1-D.\n"
           "    IndexError: an index outside the filled part of the buffer.");

  using Ranked = Buffer<RankSampler>;
  bind_common<RankSampler>(m, "RankPrioritizedReplayBuffer",
                           "The engine of rank-based prioritized replay; pe_ddpg.RankPrioritizedReplayBuffer adds "
                           "saving, loading and pickling.",
                           StateArrays{true, true}, kRankDocs)
      .def(py::init([](IntArg capacity, ShapeArg obs_shape, ShapeArg act_shape, Real alpha, SeedArg seed) {
             return std::make_unique<Ranked>(static_cast<std::size_t>(integer_argument(capacity.obj, "capacity", 1)),
                                             shape_argument(obs_shape.obj, "obs_shape"),
                                             shape_argument(act_shape.obj, "act_shape"), seed_argument(seed.obj),
                                             alpha.value);
           }),
           py::arg("capacity"), py::arg("obs_shape"), py::arg("act_shape"), py::kw_only(),
           py::arg("alpha") = 0.7, py::arg("seed") = py::none(),
           (std::string("An empty rank-based prioritized buffer.\n\nArgs:\n") + kCommonInitArgs +
            "    alpha: the exponent of the ranks, a finite number >= 0; 0 samples uniformly.\n" + kSeedArg +
            kInitRaises + "; or a negative or non-finite alpha.\n" + kMemoryRaises)
               .c_str())
      .def_property_readonly("alpha", [](const Ranked& self) { return self.core.sampler().alpha(); },
                             "The exponent of the ranks.")
      .def_property_readonly("max_priority", [](const Ranked& self) { return self.core.max_priority(); },
                             "The largest ``|delta|`` passed to update_priorities so far, at least 1: what a new "
                             "transition gets, which ranks it first.")
      .def("priorities", &priorities<RankSampler>, py::arg("indices") = py::none(),
           "The stored ``|delta|`` of some slots: the keys the ranks sort.\n\n"
           "Args:\n"
           "    indices: a 1-D array of slots in ``[0, len(self))``; None means every filled slot, in order.\n\n"
           "Returns:\n"
           "    numpy.ndarray: one float64 key per slot.\n\n"
           "Raises:\n"
           "    TypeError: indices that are not integers.\n"
           "    ValueError: indices that are not 1-D.\n"
           "    IndexError: an index outside the filled part of the buffer.")
      .def("ranks", &ranks<RankSampler>, py::arg("indices") = py::none(),
           "The ranks of some slots: 1 for the largest ``|delta|``; of equal ones, the one set last ranks first.\n\n"
           "Args:\n"
           "    indices: a 1-D array of slots in ``[0, len(self))``; None means every filled slot, in order.\n\n"
           "Returns:\n"
           "    numpy.ndarray: one int64 rank per slot, in ``[1, len(self)]``.\n\n"
           "Raises:\n"
           "    TypeError: indices that are not integers.\n"
           "    ValueError: indices that are not 1-D.\n"
           "    IndexError: an index outside the filled part of the buffer.");

  using Uniform = Buffer<UniformSampler>;
  bind_common<UniformSampler>(m, "ReplayBuffer",
                              "The engine of uniform replay; pe_ddpg.ReplayBuffer adds saving, loading and "
                              "pickling.",
                              StateArrays{false, false}, kUniformDocs)
      .def(py::init([](IntArg capacity, ShapeArg obs_shape, ShapeArg act_shape, SeedArg seed) {
             return std::make_unique<Uniform>(static_cast<std::size_t>(integer_argument(capacity.obj, "capacity", 1)),
                                              shape_argument(obs_shape.obj, "obs_shape"),
                                              shape_argument(act_shape.obj, "act_shape"), seed_argument(seed.obj));
           }),
           py::arg("capacity"), py::arg("obs_shape"), py::arg("act_shape"), py::kw_only(),
           py::arg("seed") = py::none(),
           (std::string("An empty uniform buffer.\n\nArgs:\n") + kCommonInitArgs + kSeedArg + kInitRaises + ".\n" +
            kMemoryRaises)
               .c_str())
      .def("sample_at", &sample_at<UniformSampler>, py::arg("positions"), py::arg("beta") = 0.4,
           kSampleAtDoc);
}
