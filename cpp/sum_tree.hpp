// A sum tree (with a running minimum) over the priorities of a fixed number of slots.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "memory.hpp"
#include "prefetch.hpp"

namespace pe_ddpg {

// A complete 4-ary tree stored as an array: node 0 is the root, node k has the
// children 4k + 1 ... 4k + 4, and slot i is the leaf at node first_leaf + i. Any
// capacity works: the leaves are padded to a power of four with zeros, which
// the search below never enters.
//
// Two choices carry the guarantees:
// - sums are float64 and a parent is always recomputed from its children, never
//   adjusted by the difference of an update. So the root is a fixed sum of the
//   current leaves, whatever happened before: no drift after millions of
//   updates (float32 trees, or trees that add differences, drift until they
//   sample slots of priority zero).
// - beside its sum every node keeps the minimum positive leaf of its subtree,
//   so the smallest live priority, which normalizes the importance weights, is
//   read at the root in O(1). Zero leaves count as +inf there: a slot of
//   priority zero is never sampled, so it has no weight to normalize.
//
// Why four children: a node's sum and minimum take 16 bytes, so the four
// children of a node fill exactly one 64-byte cache line (the array is placed
// so that they start on one). A search or an update then touches one line per
// level, and there are half as many levels as in a binary tree: 10 for a
// million slots instead of 20.
class SumTree {
 public:
  static constexpr double kNoMinimum = std::numeric_limits<double>::infinity();

  explicit SumTree(std::size_t capacity)
      : capacity_(capacity),
        depth_(depth_for(capacity)),
        first_leaf_(first_leaf_for(depth_)),
        nodes_(first_leaf_ + (std::size_t{1} << (2 * depth_)), Node{}, kPadding) {
    if (capacity == 0) throw std::invalid_argument("SumTree: capacity must be at least 1");
  }

  std::size_t capacity() const { return capacity_; }
  double total() const { return nodes_[0].sum; }
  // The smallest positive leaf, or +inf when every leaf is zero.
  double min_positive() const { return nodes_[0].min; }
  double leaf(std::size_t slot) const { return nodes_[first_leaf_ + slot].sum; }

  // Bytes a tree of this capacity holds, for the up-front memory check.
  // Saturates at SIZE_MAX: a capacity past kMaxCapacity, or a tree whose bytes
  // overflow a size_t, can never be allocated, and require_memory says so.
  static std::size_t bytes_for(std::size_t capacity) {
    if (capacity > kMaxCapacity) return std::numeric_limits<std::size_t>::max();
    const int depth = depth_for(capacity);
    return saturating_multiply(first_leaf_for(depth) + (std::size_t{1} << (2 * depth)) + kPadding, sizeof(Node));
  }

  // Sets leaf slots[k] to values[k] for k in [0, n), in order, so the last of
  // duplicate slots wins; then recomputes the affected ancestors one level at a
  // time. Each level's nodes are recomputed after all of their children, so a
  // node reached twice (duplicate or unsorted slots) is merely recomputed twice.
  // Slots must be < capacity and values finite and >= 0 (the callers check).
  void set(const std::int64_t* slots, const double* values, std::size_t n) {
    frontier_.resize(n);
    for (std::size_t k = 0; k < n; ++k) {
      frontier_[k] = first_leaf_ + static_cast<std::size_t>(slots[k]);
      PE_DDPG_PREFETCH_WRITE(&nodes_[frontier_[k]]);
      if (depth_ > 0) PE_DDPG_PREFETCH_WRITE(&nodes_[parent(frontier_[k])]);
    }
    for (std::size_t k = 0; k < n; ++k) nodes_[frontier_[k]] = Node{values[k], values[k] > 0.0 ? values[k] : kNoMinimum};
    std::size_t count = n;
    for (int level = 0; level < depth_; ++level) {
      std::size_t kept = 0, previous = SIZE_MAX;
      for (std::size_t k = 0; k < count; ++k) {
        const std::size_t up = parent(frontier_[k]);
        // Sorted slots (what sample() returns) share ancestors; skip the repeats.
        if (up == previous) continue;
        recompute(up);
        // The next level writes the grandparent: fetch it while this level finishes.
        if (up > 0) PE_DDPG_PREFETCH_WRITE(&nodes_[parent(up)]);
        frontier_[kept++] = up;
        previous = up;
      }
      count = kept;
    }
  }

  // Replaces every leaf: slot i < n gets values[i], the rest zero; then rebuilds
  // all parents, O(capacity). Values must be finite and >= 0.
  void assign(const double* values, std::size_t n) {
    for (std::size_t node = first_leaf_; node < nodes_.size(); ++node) {
      const double value = node - first_leaf_ < n ? values[node - first_leaf_] : 0.0;
      nodes_[node] = Node{value, value > 0.0 ? value : kNoMinimum};
    }
    for (std::size_t node = first_leaf_; node-- > 0;) recompute(node);
  }

  // For each t in [0, n), finds the slot whose prefix range [sum of the leaves
  // before it, that sum + its leaf) contains targets[t], and writes it to
  // slots[t]. Every target must be >= 0, and the total positive (the caller checks).
  //
  // The whole batch walks down together, one level at a time. The descents are
  // independent, so their cache misses overlap instead of queueing, and each
  // step prefetches the line of children that the next pass will read: a
  // whole pass over the batch lies between the prefetch and the use.
  //
  // The walk takes the child whose prefix range holds the target. Rounding can
  // put a target on a boundary or at (or past) the total, and then that rule can
  // end on a leaf of priority zero (padding, or eps = 0). Those rare targets are
  // walked again by the careful rule of descend_positive(), which never enters a
  // subtree of sum zero; so every returned slot has a positive priority.
  //
  // Sorted targets (stratified batches are) skip the top of the tree: one
  // sweep along a level with about as many nodes as targets puts every target
  // in its node there, instead of a walk down to it for each one.
  void find(const double* targets, std::size_t n, std::int64_t* slots) const {
    residuals_.assign(targets, targets + n);
    walk_.assign(n, 0);
    const int start = std::is_sorted(targets, targets + n) ? sweep_level(n) : 0;
    if (start > 0) sweep(start, walk_.data(), residuals_.data(), n);
    for (std::size_t begin = 0; begin < n; begin += kBlock) {
      const std::size_t count = std::min(n - begin, kBlock);
      for (int level = start; level < depth_; ++level)
        walk_one_level(walk_.data() + begin, residuals_.data() + begin, count);
    }
    for (std::size_t t = 0; t < n; ++t) {
      if (nodes_[walk_[t]].sum > 0.0) slots[t] = static_cast<std::int64_t>(walk_[t] - first_leaf_);
      else slots[t] = descend_positive(targets[t]);
    }
  }

 private:
  struct Node {
    double sum = 0.0;
    double min = kNoMinimum;
  };

  // Node 0 lies this many nodes past a cache line, so every group of four
  // children (nodes 4k + 1 ... 4k + 4) starts on one.
  static constexpr std::size_t kPadding = 3;
  // Queries walked down together: their residuals and nodes (8 KiB) stay in L1.
  static constexpr std::size_t kBlock = 512;

  // 4^31, the largest power of four a size_t holds: 4^d for a larger capacity
  // would shift by 64 bits or more (undefined behaviour, in practice an endless loop).
  static constexpr std::size_t kMaxCapacity = std::size_t{1} << 62;

  // The smallest depth d with 4^d >= capacity.
  static int depth_for(std::size_t capacity) {
    if (capacity > kMaxCapacity)
      throw OutOfMemory("SumTree: a capacity of " + std::to_string(capacity) + " slots can never fit in memory");
    int depth = 0;
    while ((std::size_t{1} << (2 * depth)) < capacity) ++depth;
    return depth;
  }
  // Nodes above the leaves: 1 + 4 + ... + 4^(depth - 1).
  static std::size_t first_leaf_for(int depth) { return ((std::size_t{1} << (2 * depth)) - 1) / 3; }
  static std::size_t parent(std::size_t node) { return (node - 1) >> 2; }

  // The deepest level with at most n nodes, above the leaves (0: none worth it).
  int sweep_level(std::size_t n) const {
    int level = 0;
    while (level + 1 < depth_ && (std::size_t{1} << (2 * (level + 1))) <= n) ++level;
    return level;
  }

  // Puts each of the sorted targets in the node of `level` whose prefix range
  // holds it, by one pass along that level's nodes, left to right. The running
  // prefix is summed along the level rather than down the tree, so a target
  // within rounding of a boundary may land on either side of it; either is a
  // correct draw, and a landing in a zero subtree is caught after the walk.
  void sweep(int level, std::size_t* node, double* residual, std::size_t n) const {
    const std::size_t first = first_leaf_for(level), last = first + (std::size_t{1} << (2 * level)) - 1;
    std::size_t current = first;
    double prefix = 0.0;
    for (std::size_t t = 0; t < n; ++t) {
      while (current < last && residual[t] >= prefix + nodes_[current].sum) prefix += nodes_[current++].sum;
      node[t] = current;
      residual[t] -= prefix;
    }
  }

  // Moves each node one level down, to the child whose prefix range holds its
  // residual target. The prefix sums grow with the child's position, so the
  // number of them at or below the target is the child.
  void walk_one_level(std::size_t* __restrict node, double* __restrict residual, std::size_t count) const {
    const Node* __restrict nodes = nodes_.data();
    const std::size_t last_group = nodes_.size() - 4;
    for (std::size_t t = 0; t < count; ++t) {
      const Node* children = nodes + 4 * node[t] + 1;
      const double target = residual[t];
      const double prefix[4] = {0.0, children[0].sum, children[0].sum + children[1].sum,
                                (children[0].sum + children[1].sum) + children[2].sum};
      // An index, not branches: the direction is a coin flip, a branch would mispredict.
      const std::size_t child = static_cast<std::size_t>(target >= prefix[1]) +
                                static_cast<std::size_t>(target >= prefix[2]) +
                                static_cast<std::size_t>(target >= prefix[3]);
      residual[t] = target - prefix[child];
      node[t] = 4 * node[t] + 1 + child;
      PE_DDPG_PREFETCH(nodes + std::min(4 * node[t] + 1, last_group));
    }
  }

  // One target, walked by the rule "take the last child whose prefix sum is at
  // most the target AND whose sum is positive": every visited node then has a
  // positive sum, so the walk ends on a positive leaf (the last one for a
  // target at or past the total).
  std::int64_t descend_positive(double target) const {
    std::size_t node = 0;
    for (int level = 0; level < depth_; ++level) {
      const std::size_t first = 4 * node + 1;
      std::size_t chosen = first;
      double prefix = 0.0, chosen_prefix = 0.0;
      for (std::size_t child = first; child < first + 4; ++child) {
        if (child > first && target >= prefix && nodes_[child].sum > 0.0) {
          chosen = child;
          chosen_prefix = prefix;
        }
        prefix += nodes_[child].sum;
      }
      target -= chosen_prefix;
      node = chosen;
    }
    return static_cast<std::int64_t>(node - first_leaf_);
  }

  void recompute(std::size_t node) {
    const Node* c = &nodes_[4 * node + 1];
    nodes_[node] = Node{(c[0].sum + c[1].sum) + (c[2].sum + c[3].sum),
                        std::min(std::min(c[0].min, c[1].min), std::min(c[2].min, c[3].min))};
  }

  std::size_t capacity_;
  int depth_;
  std::size_t first_leaf_;
  LargeArray<Node> nodes_;
  // Scratch, kept to avoid allocations per call.
  std::vector<std::size_t> frontier_;
  mutable std::vector<double> residuals_;
  mutable std::vector<std::size_t> walk_;
};

}  // namespace pe_ddpg
