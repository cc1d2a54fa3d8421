// Which slots a batch draws: uniformly, or in proportion to their priorities.
#pragma once

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "format.hpp"
#include "rng.hpp"
#include "sum_tree.hpp"

namespace pe_ddpg {

// Both samplers have the same interface, so the replay buffer is written once:
//   on_write(slots, n)                      new transitions were stored there
//   draw(size, n, rng, slots)               n slots in [0, size)
//   locate(size, positions, n, slots)       the slots at given positions in [0, 1) of the distribution
//   weigh(slots, n, beta, weights)          their importance weights
//   update(slots, priorities, keep, n)      new priorities (a no-op for the uniform sampler)

// Uniform sampling with replacement, as in DDPG: every weight is 1.
class UniformSampler {
 public:
  explicit UniformSampler(std::size_t /*capacity*/) {}

  static std::size_t bytes_for(std::size_t /*capacity*/) { return 0; }
  static void check_arguments() {}

  void on_write(const std::int64_t*, std::size_t) {}

  void draw(std::size_t size, std::size_t n, Rng& rng, std::int64_t* slots) {
    for (std::size_t k = 0; k < n; ++k) slots[k] = static_cast<std::int64_t>(rng.below(size));
  }

  // Position u picks slot floor(u * size): a uniform u gives a uniform slot.
  void locate(std::size_t size, const double* positions, std::size_t n, std::int64_t* slots) const {
    const double last = static_cast<double>(size - 1);
    for (std::size_t k = 0; k < n; ++k)
      slots[k] = static_cast<std::int64_t>(std::min(std::floor(positions[k] * static_cast<double>(size)), last));
  }

  void weigh(const std::int64_t*, std::size_t n, double /*beta*/, float* weights) const {
    std::fill(weights, weights + n, 1.0f);
  }

  void update(const std::int64_t*, const double*, const std::uint8_t*, std::size_t) {}

  void check_restore(const double*, std::size_t, double) const {}
  void restore(const double*, std::size_t, double) {}
  void export_priorities(double*, std::size_t) const {}
  double max_priority() const { return 1.0; }
};

// Proportional prioritization (Schaul et al., 2016), as in the thesis: slot i is
// drawn with probability P(i) = p_i / sum_k p_k, where p_i = (|delta_i| + eps)^alpha
// is what the tree stores, and weighted by w_i = (N P(i))^-beta / max_j (N P(j))^-beta.
//
// With min_priority > 0 the tree stores p_i = max(|delta_i| + eps, min_priority)^alpha
// instead: LAP's rule (Fujimoto et al., 2020, "An Equivalence between Loss
// Functions and Non-Uniform Sampling in Experience Replay"), max(|delta|, 1)^alpha
// for min_priority = 1 and eps = 0. min_priority = 0 is the plain rule above.
class PrioritizedSampler {
 public:
  PrioritizedSampler(std::size_t capacity, double alpha, double eps, double min_priority = 0.0)
      : tree_(capacity), alpha_(alpha), eps_(eps), min_priority_(min_priority),
        // Any sum of at most leaf-count leaves below this stays finite, with room for rounding.
        max_leaf_(std::numeric_limits<double>::max() / (4.0 * static_cast<double>(capacity))) {
    check_arguments(alpha, eps, min_priority);
    refresh_new_priority();
    // The first transitions get (1 + eps)^alpha: past the limit (or inf) the
    // sum would overflow and the weights turn NaN, so refuse such a pair.
    if (!(new_priority_ <= max_leaf_)) {
      const std::string rule = min_priority > 0.0 ? "max(1 + eps, min_priority)^alpha" : "(1 + eps)^alpha";
      const std::string min_text = min_priority > 0.0 ? ", min_priority = " + number_text(min_priority) : "";
      throw std::invalid_argument("alpha = " + number_text(alpha) + " and eps = " + number_text(eps) + min_text +
                                  " give new transitions the priority " + rule + " = " + number_text(new_priority_) +
                                  ", more than the " + number_text(max_leaf_) + " a buffer of this capacity can sum");
    }
  }

  static void check_arguments(double alpha, double eps, double min_priority = 0.0) {
    if (!(alpha >= 0.0) || !std::isfinite(alpha))
      throw std::invalid_argument("alpha must be a finite number >= 0, got " + number_text(alpha));
    if (!(eps >= 0.0) || !std::isfinite(eps))
      throw std::invalid_argument("eps must be a finite number >= 0, got " + number_text(eps));
    if (!(min_priority >= 0.0) || !std::isfinite(min_priority))
      throw std::invalid_argument("min_priority must be a finite number >= 0, got " + number_text(min_priority));
  }

  static std::size_t bytes_for(std::size_t capacity) { return SumTree::bytes_for(capacity); }

  double alpha() const { return alpha_; }
  double eps() const { return eps_; }
  double min_priority() const { return min_priority_; }
  const SumTree& tree() const { return tree_; }
  // What slot holds: its p_i.
  double priority(std::size_t slot) const { return tree_.leaf(slot); }
  // The largest |delta| seen so far, at least 1 (Algorithm 1 starts from p_1 = 1).
  double max_priority() const { return max_priority_; }

  // A new transition gets the priority of the largest |delta| seen so far, so
  // that it is replayed soon, before its own TD error is known.
  void on_write(const std::int64_t* slots, std::size_t n) {
    values_.assign(n, new_priority_);
    tree_.set(slots, values_.data(), n);
  }

  // Stratified sampling: [0, total) is cut into n equal ranges and one target is
  // drawn uniformly in each. The targets come out sorted, so the batch shares
  // the upper paths of the tree and the slots come out sorted too.
  void draw(std::size_t /*size*/, std::size_t n, Rng& rng, std::int64_t* slots) {
    const double total = tree_.total();
    if (!(total > 0.0))
      throw std::invalid_argument("cannot sample: every stored priority is zero (eps = 0 and every |td error| was 0)");
    const double stride = total / static_cast<double>(n);
    targets_.resize(n);
    for (std::size_t k = 0; k < n; ++k) targets_[k] = (static_cast<double>(k) + rng.uniform()) * stride;
    tree_.find(targets_.data(), n, slots);
  }

  // Position u picks the slot whose share of [0, total) holds u * total, so a
  // uniform u draws slot i with probability P(i). The caller chooses the
  // positions: a learner that samples several buffers as one stratifies over
  // all of them and hands each its part, scaled to [0, 1).
  void locate(std::size_t /*size*/, const double* positions, std::size_t n, std::int64_t* slots) {
    const double total = tree_.total();
    if (!(total > 0.0))
      throw std::invalid_argument("cannot sample: every stored priority is zero (eps = 0 and every |td error| was 0)");
    targets_.resize(n);
    for (std::size_t k = 0; k < n; ++k) targets_[k] = positions[k] * total;
    tree_.find(targets_.data(), n, slots);
  }

  void weigh(const std::int64_t* slots, std::size_t n, double beta, float* weights) const {
    // (N P(i))^-beta / max_j (N P(j))^-beta = (p_min / p_i)^beta: the N and the
    // total cancel, the ratio is <= 1, and beta = 0 gives exactly 1.
    const double p_min = tree_.min_positive();
    if (beta == 0.0) {
      std::fill(weights, weights + n, 1.0f);
    } else if (beta == 1.0) {
      for (std::size_t k = 0; k < n; ++k) weights[k] = static_cast<float>(p_min / tree_.leaf(static_cast<std::size_t>(slots[k])));
    } else {
      // exp(beta (ln p_min - ln p_i)), in double and rounded once to float32:
      // cheaper than pow, and its error (about 1e-13 relative) is far below
      // float32's 6e-8. (A float32 pow is not enough: beta rounded to float32
      // is off by up to 2^-25, an error multiplied by |ln ratio|.) Through the
      // logarithms, priorities more than 308 decades apart, whose ratio
      // underflows a double, still get their weight (1e-448 ** 0.0625 = 1e-28).
      const double log_min = std::log(p_min);
      for (std::size_t k = 0; k < n; ++k)
        weights[k] = static_cast<float>(std::exp(beta * (log_min - std::log(tree_.leaf(static_cast<std::size_t>(slots[k]))))));
    }
  }

  // Stores (|priorities[k]| + eps)^alpha (or the min_priority rule) at slots[k] for every k with keep[k]
  // (all k when keep is null), in order: the last of duplicate slots wins.
  // Every value is computed and checked first: if one is so large that the
  // sum of the tree could overflow, this throws std::invalid_argument, naming
  // it, and changes nothing. The priorities must be finite (the caller checks).
  void update(const std::int64_t* slots, const double* priorities, const std::uint8_t* keep, std::size_t n) {
    kept_slots_.clear();
    values_.clear();
    double largest = max_priority_;
    for (std::size_t k = 0; k < n; ++k) {
      if (keep && !keep[k]) continue;
      const double magnitude = std::fabs(priorities[k]);
      const double value = transform(magnitude);
      if (!(value <= max_leaf_))
        throw std::invalid_argument("priorities[" + std::to_string(k) + "] = " + number_text(priorities[k]) +
                                    " is too large: (|p| + eps)^alpha must not exceed " + number_text(max_leaf_));
      kept_slots_.push_back(slots[k]);
      values_.push_back(value);
      largest = std::max(largest, magnitude);
    }
    max_priority_ = largest;
    refresh_new_priority();
    tree_.set(kept_slots_.data(), values_.data(), kept_slots_.size());
  }

  // A snapshot for load: the stored priorities of slots [0, size).
  // check_restore throws unless restore would give a reachable state.
  void check_restore(const double* leaves, std::size_t size, double max_priority) const {
    if (!(max_priority >= 1.0) || transform(max_priority) > max_leaf_)
      throw std::invalid_argument("max_priority must be >= 1 and storable, got " + number_text(max_priority));
    // No stored priority exceeds that of the largest |delta| seen: the
    // transform is monotone and the maximum only grows. With a min_priority,
    // none is below that of |delta| = 0 either.
    const double ceiling = transform(max_priority);
    const double floor = min_priority_ > 0.0 ? transform(0.0) : 0.0;
    for (std::size_t i = 0; i < size; ++i)
      if (!(leaves[i] >= floor && leaves[i] <= ceiling))
        throw std::invalid_argument("priority of stored transition " + std::to_string(i) +
                                    " is negative, not a number or outside what max_priority and min_priority allow");
  }

  void restore(const double* leaves, std::size_t size, double max_priority) {
    tree_.assign(leaves, size);
    max_priority_ = max_priority;
    refresh_new_priority();
  }

  void export_priorities(double* out, std::size_t size) const {
    for (std::size_t i = 0; i < size; ++i) out[i] = tree_.leaf(i);
  }

 private:
  double transform(double magnitude) const {
    double base = magnitude + eps_;
    if (min_priority_ > 0.0) base = std::max(base, min_priority_);
    // alpha = 1 (no prioritization exponent) and alpha = 0 (uniform) skip pow: exact and cheaper.
    if (alpha_ == 1.0) return base;
    if (alpha_ == 0.0) return 1.0;
    return std::pow(base, alpha_);
  }

  void refresh_new_priority() { new_priority_ = transform(max_priority_); }

  SumTree tree_;
  double alpha_;
  double eps_;
  double min_priority_;
  double max_leaf_;
  double max_priority_ = 1.0;
  double new_priority_ = 1.0;
  // Scratch, kept to avoid allocations per call.
  std::vector<double> targets_;
  std::vector<double> values_;
  std::vector<std::int64_t> kept_slots_;
};

}  // namespace pe_ddpg
