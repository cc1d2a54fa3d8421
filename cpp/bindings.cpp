// Python bindings: translate numpy arrays to and from the engine, nothing more.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cfloat>
#include <cmath>
#include <cstdint>
#include <memory>
#include <random>
#include <string>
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
  py::array obs, act, reward, next_obs, terminated, steps, weights, indices, generations;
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
py::int_ add(Buffer<Sampler>& self, py::handle obs, py::handle act, py::handle reward, py::handle next_obs,
             py::handle terminated, py::handle steps) {
  const TransitionInput<Sampler> in(self, obs, act, reward, next_obs, terminated, steps);
  std::int64_t slot = 0;
  self.core.extend(in.fields(), 1, &slot);
  return py::int_(slot);
}

template <class Sampler>
py::array_t<std::int64_t> extend(Buffer<Sampler>& self, py::handle obs, py::handle act, py::handle reward,
                                 py::handle next_obs, py::handle terminated, py::handle steps) {
  const TransitionInput<Sampler> in(self, obs, act, reward, next_obs, terminated, steps, " (one row per row of obs)");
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
Batch sample(Buffer<Sampler>& self, py::handle batch_size, double beta) {
  const auto n = static_cast<std::size_t>(integer_argument(batch_size, "batch_size", 1));
  return fresh_batch(self, static_cast<py::ssize_t>(n), [&](const TransitionFields<float>& out, float* weights,
                                                            std::int64_t* indices, std::int64_t* generations) {
    self.core.sample(n, beta, out, weights, indices, generations);
  });
}

template <class Sampler>
Batch sample_at(Buffer<Sampler>& self, py::handle positions_in, double beta) {
  const auto positions = float64_array(positions_in, "positions");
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
void update_priorities(Buffer<Sampler>& self, py::handle indices_in, py::handle priorities_in,
                       py::handle generations_in) {
  const auto indices = vector_argument(indices_in, "indices");
  const auto priorities = float64_array(priorities_in, "priorities");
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
py::array_t<std::int64_t> slots_argument(const Buffer<Sampler>& self, py::handle indices_in) {
  if (!indices_in.is_none()) return vector_argument(indices_in, "indices");
  const auto size = static_cast<py::ssize_t>(self.core.size());
  py::array_t<std::int64_t> indices(size);
  for (py::ssize_t i = 0; i < size; ++i) indices.mutable_data()[i] = i;
  return indices;
}

template <class Sampler>
py::array_t<double> priorities(const Buffer<Sampler>& self, py::handle indices_in) {
  const auto indices = slots_argument(self, indices_in);
  py::array_t<double> out(indices.shape(0));
  self.core.priorities(indices.data(), static_cast<std::size_t>(indices.shape(0)), out.mutable_data());
  return out;
}

template <class Sampler>
py::array_t<std::int64_t> ranks(const Buffer<Sampler>& self, py::handle indices_in) {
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

template <class Sampler>
py::class_<Buffer<Sampler>> bind_common(py::module_& m, const char* name, StateArrays kind) {
  using Self = Buffer<Sampler>;
  py::class_<Self> cls(m, name);
  cls.def("add", &add<Sampler>, py::arg("obs"), py::arg("act"), py::arg("reward"), py::arg("next_obs"),
          py::arg("terminated"), py::arg("steps") = py::none())
      .def("extend", &extend<Sampler>, py::arg("obs"), py::arg("act"), py::arg("reward"), py::arg("next_obs"),
           py::arg("terminated"), py::arg("steps") = py::none())
      .def("sample", &sample<Sampler>, py::arg("batch_size"), py::arg("beta") = 0.4)
      .def("update_priorities", &update_priorities<Sampler>, py::arg("indices"), py::arg("priorities"),
           py::arg("generations") = py::none())
      .def("__len__", [](const Self& self) { return self.core.size(); })
      .def_property_readonly("capacity", [](const Self& self) { return self.core.capacity(); })
      .def_property_readonly("obs_shape", [](const Self& self) { return shape_tuple(self.obs_shape); })
      .def_property_readonly("act_shape", [](const Self& self) { return shape_tuple(self.act_shape); })
      .def("_export_state", [kind](const Self& self) { return export_state(self, kind); })
      .def("_restore_state", [kind](Self& self, const py::dict& state) { restore_state(self, state, kind); });
  return cls;
}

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
      [](double seconds, double spin) {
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
      "Return after `seconds` (at once if not above 0): sleep until `spin` seconds before, then busy-wait; "
      "without the GIL. Returns how many seconds after that moment the wait ended.");

  // For pe_ddpg.scheduling's real-time control thread: Python's os module has no mlockall.
  m.def("lock_memory", &pe_ddpg::lock_memory,
        "Lock every page of the process in RAM, now and as it maps more (mlockall with MCL_CURRENT | MCL_FUTURE). "
        "Returns 0, or the errno that refused it (ENOSYS where the system has no mlockall).");
  m.def("unlock_memory", &pe_ddpg::unlock_memory,
        "Undo lock_memory (munlockall). Returns 0, or the errno that refused it.");

  py::class_<Batch>(m, "Batch")
      .def_readonly("obs", &Batch::obs)
      .def_readonly("act", &Batch::act)
      .def_readonly("reward", &Batch::reward)
      .def_readonly("next_obs", &Batch::next_obs)
      .def_readonly("terminated", &Batch::terminated)
      .def_readonly("steps", &Batch::steps)
      .def_readonly("weights", &Batch::weights)
      .def_readonly("indices", &Batch::indices)
      .def_readonly("generations", &Batch::generations)
      .def("__len__", [](const Batch& batch) { return batch.indices.shape(0); })
      .def("__repr__", [](const Batch& batch) {
        return "Batch(size=" + std::to_string(batch.indices.shape(0)) + ", obs_shape=" +
               shape_text(Shape(batch.obs.shape() + 1, batch.obs.shape() + batch.obs.ndim())) + ")";
      });

  using Prioritized = Buffer<PrioritizedSampler>;
  bind_common<PrioritizedSampler>(m, "PrioritizedReplayBuffer", StateArrays{true, false})
      .def(py::init([](py::handle capacity, py::handle obs_shape, py::handle act_shape, double alpha, double eps,
                       double min_priority, py::handle seed) {
             return std::make_unique<Prioritized>(
                 static_cast<std::size_t>(integer_argument(capacity, "capacity", 1)),
                 shape_argument(obs_shape, "obs_shape"), shape_argument(act_shape, "act_shape"),
                 seed_argument(seed), alpha, eps, min_priority);
           }),
           py::arg("capacity"), py::arg("obs_shape"), py::arg("act_shape"), py::kw_only(), py::arg("alpha") = 0.6,
           py::arg("eps") = 1e-6, py::arg("min_priority") = 0.0, py::arg("seed") = py::none())
      .def_property_readonly("alpha", [](const Prioritized& self) { return self.core.sampler().alpha(); })
      .def_property_readonly("eps", [](const Prioritized& self) { return self.core.sampler().eps(); })
      .def_property_readonly("min_priority",
                             [](const Prioritized& self) { return self.core.sampler().min_priority(); })
      .def_property_readonly("max_priority", [](const Prioritized& self) { return self.core.max_priority(); })
      .def_property_readonly("total_priority", [](const Prioritized& self) { return self.core.total_priority(); })
      .def_property_readonly("min_stored_priority",
                             [](const Prioritized& self) { return self.core.min_stored_priority(); })
      // Sampling several shards as one buffer (pe_ddpg.distributed) needs positions in the distribution;
      // the rank-based sampler has no such inverse yet.
      .def("sample_at", &sample_at<PrioritizedSampler>, py::arg("positions"), py::arg("beta") = 0.4)
      .def("priorities", &priorities<PrioritizedSampler>, py::arg("indices") = py::none());

  using Ranked = Buffer<RankSampler>;
  bind_common<RankSampler>(m, "RankPrioritizedReplayBuffer", StateArrays{true, true})
      .def(py::init([](py::handle capacity, py::handle obs_shape, py::handle act_shape, double alpha,
                       py::handle seed) {
             return std::make_unique<Ranked>(static_cast<std::size_t>(integer_argument(capacity, "capacity", 1)),
                                             shape_argument(obs_shape, "obs_shape"),
                                             shape_argument(act_shape, "act_shape"), seed_argument(seed), alpha);
           }),
           py::arg("capacity"), py::arg("obs_shape"), py::arg("act_shape"), py::kw_only(), py::arg("alpha") = 0.7,
           py::arg("seed") = py::none())
      .def_property_readonly("alpha", [](const Ranked& self) { return self.core.sampler().alpha(); })
      .def_property_readonly("max_priority", [](const Ranked& self) { return self.core.max_priority(); })
      .def("priorities", &priorities<RankSampler>, py::arg("indices") = py::none())
      .def("ranks", &ranks<RankSampler>, py::arg("indices") = py::none());

  using Uniform = Buffer<UniformSampler>;
  bind_common<UniformSampler>(m, "ReplayBuffer", StateArrays{false, false})
      .def(py::init([](py::handle capacity, py::handle obs_shape, py::handle act_shape, py::handle seed) {
             return std::make_unique<Uniform>(static_cast<std::size_t>(integer_argument(capacity, "capacity", 1)),
                                              shape_argument(obs_shape, "obs_shape"),
                                              shape_argument(act_shape, "act_shape"), seed_argument(seed));
           }),
           py::arg("capacity"), py::arg("obs_shape"), py::arg("act_shape"), py::kw_only(),
           py::arg("seed") = py::none())
      .def("sample_at", &sample_at<UniformSampler>, py::arg("positions"), py::arg("beta") = 0.4);
}
