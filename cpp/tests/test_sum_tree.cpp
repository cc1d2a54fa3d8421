// SumTree: totals, minimum, set/assign, and find against a brute-force prefix search.
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "check.hpp"
#include "rng.hpp"
#include "sum_tree.hpp"
#include "support.hpp"

using pe_ddpg::Rng;
using pe_ddpg::SumTree;
using pe_ddpg_test::brute_find;
using pe_ddpg_test::fsum;
using pe_ddpg_test::prefix_sums;

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

// 1..70 (every shape of a small tree), then powers of four and their neighbours.
std::vector<std::size_t> capacities() {
  std::vector<std::size_t> out;
  for (std::size_t c = 1; c <= 70; ++c) out.push_back(c);
  for (std::size_t c : {255, 256, 257, 1000, 1023, 1024, 1025, 4095, 4096, 4097, 65535, 65536, 65537, 262145})
    out.push_back(c);
  return out;
}

double min_positive_of(const std::vector<double>& leaves) {
  double m = kInf;
  for (double v : leaves)
    if (v > 0.0 && v < m) m = v;
  return m;
}

// Sets every leaf through SumTree::set, in a shuffled order, in batches that
// repeat slots with wrong values before the right one: the last write wins.
void fill_shuffled(SumTree& tree, const std::vector<double>& leaves, Rng& rng) {
  const std::size_t n = leaves.size();
  std::vector<std::int64_t> order(n);
  for (std::size_t i = 0; i < n; ++i) order[i] = static_cast<std::int64_t>(i);
  for (std::size_t i = n; i > 1; --i) std::swap(order[i - 1], order[rng.below(i)]);
  std::vector<std::int64_t> slots;
  std::vector<double> values;
  for (std::size_t k = 0; k < n; ++k) {
    const auto slot = order[k];
    if (rng.below(4) == 0) {  // a decoy, overwritten later in the same batch
      slots.push_back(slot);
      values.push_back(static_cast<double>(rng.below(1000)) + 0.25);
    }
    slots.push_back(slot);
    values.push_back(leaves[static_cast<std::size_t>(slot)]);
    if (slots.size() >= 97 || k + 1 == n) {
      tree.set(slots.data(), values.data(), slots.size());
      slots.clear();
      values.clear();
    }
  }
}

// Every returned slot is in range and has a positive leaf.
bool valid_slot(const SumTree& tree, std::int64_t slot) {
  return slot >= 0 && static_cast<std::size_t>(slot) < tree.capacity() && tree.leaf(static_cast<std::size_t>(slot)) > 0.0;
}

}  // namespace

TEST(capacity_zero_is_rejected) { CHECK_THROWS(SumTree(0), std::invalid_argument); }

TEST(fresh_tree_is_empty) {
  for (std::size_t capacity : {1, 2, 4, 5, 17, 1000}) {
    const SumTree tree(capacity);
    CHECK_EQ(tree.capacity(), capacity);
    CHECK_EQ(tree.total(), 0.0);
    CHECK_EQ(tree.min_positive(), kInf);
    for (std::size_t i = 0; i < capacity; ++i) CHECK_EQ(tree.leaf(i), 0.0);
  }
}

// Small-integer leaves make every sum exact, so find must agree with the
// brute-force search exactly, boundaries and targets >= total included.
TEST(find_matches_brute_force_exactly_for_integer_leaves) {
  Rng rng(1);
  for (std::size_t capacity : capacities()) {
    std::vector<double> leaves(capacity);
    for (auto& v : leaves) v = rng.below(10) < 3 ? 0.0 : static_cast<double>(1 + rng.below(8));
    if (min_positive_of(leaves) == kInf) leaves[rng.below(capacity)] = 1.0;
    SumTree tree(capacity);
    fill_shuffled(tree, leaves, rng);

    for (std::size_t i = 0; i < capacity; ++i) REQUIRE(tree.leaf(i) == leaves[i]);
    const std::vector<double> prefix = prefix_sums(leaves);
    const double total = prefix.back();
    CHECK_EQ(tree.total(), total);
    CHECK_EQ(tree.total(), fsum(leaves));
    CHECK_EQ(tree.min_positive(), min_positive_of(leaves));

    std::vector<double> targets{0.0, total, std::nextafter(total, 0.0), std::nextafter(total, kInf),
                                total + 1.0, 4.0 * total, 1e300};
    for (std::size_t i = 0; i <= capacity; ++i) {
      targets.push_back(prefix[i]);
      targets.push_back(prefix[i] + 0.5);
      targets.push_back(std::nextafter(prefix[i], kInf));
      if (prefix[i] > 0.0) targets.push_back(std::nextafter(prefix[i], 0.0));
    }
    for (int k = 0; k < 200; ++k) targets.push_back(rng.uniform() * total);
    // One batch (walked in blocks of 512) and a few lone targets.
    std::vector<std::int64_t> slots(targets.size(), -7);
    tree.find(targets.data(), targets.size(), slots.data());
    long mismatches = 0;
    for (std::size_t t = 0; t < targets.size(); ++t) {
      if (!valid_slot(tree, slots[t]) || slots[t] != brute_find(leaves, prefix, targets[t])) {
        if (++mismatches <= 3)
          FAIL("capacity " + std::to_string(capacity) + ", target " + pe_ddpg_test::show(targets[t]) + ": found " +
               std::to_string(slots[t]) + ", expected " + std::to_string(brute_find(leaves, prefix, targets[t])));
      }
    }
    CHECK_EQ(mismatches, 0L);
    for (std::size_t t = 0; t < targets.size(); t += targets.size() / 5 + 1) {
      std::int64_t one = -7;
      tree.find(&targets[t], 1, &one);
      CHECK_EQ(one, slots[t]);
    }
  }
}

// Leaves spanning 1e-8 .. 1e8 with zeros between: the total is within 1e-12
// of the exact sum, and every found slot holds its target up to rounding.
TEST(find_is_within_rounding_of_brute_force_for_real_leaves) {
  Rng rng(2);
  for (std::size_t capacity : {1, 2, 3, 5, 16, 17, 64, 65, 333, 1000, 4097, 100000}) {
    std::vector<double> leaves(capacity);
    for (auto& v : leaves) v = rng.below(5) == 0 ? 0.0 : pe_ddpg_test::log_uniform(rng, 1e-8, 1e8);
    leaves[capacity - 1] = pe_ddpg_test::log_uniform(rng, 1e-8, 1e-7);
    SumTree tree(capacity);
    fill_shuffled(tree, leaves, rng);
    const std::vector<double> prefix = prefix_sums(leaves);
    const double exact = fsum(leaves);
    CHECK_REL(tree.total(), exact, 1e-12);
    CHECK_EQ(tree.min_positive(), min_positive_of(leaves));

    const double tolerance = 1e-12 * exact;
    std::vector<double> targets{0.0, tree.total(), std::nextafter(tree.total(), 0.0), exact, 2.0 * exact};
    for (std::size_t i = 0; i <= capacity; i += 1 + capacity / 3000) {
      targets.push_back(prefix[i]);
      targets.push_back(std::nextafter(prefix[i], kInf));
      if (prefix[i] > 0.0) targets.push_back(std::nextafter(prefix[i], 0.0));
    }
    for (int k = 0; k < 3000; ++k) targets.push_back(rng.uniform() * tree.total());
    std::vector<std::int64_t> slots(targets.size());
    tree.find(targets.data(), targets.size(), slots.data());
    long bad = 0;
    for (std::size_t t = 0; t < targets.size(); ++t) {
      const std::int64_t slot = slots[t];
      if (!valid_slot(tree, slot)) {
        ++bad;
        continue;
      }
      const double target = std::min(targets[t], exact);
      const auto s = static_cast<std::size_t>(slot);
      if (!(prefix[s] - tolerance <= target && target <= prefix[s + 1] + tolerance)) ++bad;
      // Away from every boundary, rounding cannot matter: the very same slot.
      const std::int64_t expected = brute_find(leaves, prefix, target);
      if (target < exact - tolerance && expected >= 0) {
        const auto e = static_cast<std::size_t>(expected);
        if (target > prefix[e] + tolerance && target < prefix[e + 1] - tolerance && slot != expected) ++bad;
      }
    }
    CHECK_EQ(bad, 0L);
  }
}

TEST(one_positive_leaf_is_always_found) {
  for (std::size_t capacity : {1, 2, 3, 4, 5, 15, 16, 17, 63, 64, 65, 1000, 4097}) {
    for (std::size_t where : {std::size_t{0}, capacity / 2, capacity - 1}) {
      for (double value : {1.0, 1e-300, 4.9e-324, 0.1, 1e300}) {
        SumTree tree(capacity);
        const auto slot = static_cast<std::int64_t>(where);
        tree.set(&slot, &value, 1);
        CHECK_EQ(tree.total(), value);
        CHECK_EQ(tree.min_positive(), value);
        const double targets[] = {0.0, value / 2, std::nextafter(value, 0.0), value, 2 * value, 1e308, kInf};
        std::int64_t found[7];
        tree.find(targets, 7, found);
        for (std::int64_t f : found) CHECK_EQ(f, slot);
      }
    }
  }
}

// eps = 0: most priorities are zero. Rounded boundaries, targets at and past
// the total: no zero slot, no padding slot, ever.
TEST(mostly_zero_leaves_never_yield_a_zero_slot) {
  Rng rng(3);
  for (std::size_t capacity : {7, 65, 1000, 10000, 65537}) {
    for (int round = 0; round < 6; ++round) {
      std::vector<double> leaves(capacity, 0.0);
      const std::size_t live = 1 + rng.below(12);
      for (std::size_t k = 0; k < live; ++k)
        leaves[rng.below(capacity)] = round % 2 ? 0.1 * static_cast<double>(1 + rng.below(3))
                                                : pe_ddpg_test::log_uniform(rng, 1e-300, 1e300);
      SumTree tree(capacity);
      fill_shuffled(tree, leaves, rng);
      CHECK_REL(tree.total(), fsum(leaves), 1e-12);
      // Boundaries as floating-point prefix sums, in both orders of summation,
      // and their neighbours: the targets most likely to land on a zero leaf.
      std::vector<double> targets{0.0, tree.total(), std::nextafter(tree.total(), 0.0),
                                  std::nextafter(tree.total(), kInf), 3 * tree.total()};
      double forward = 0.0;
      for (double v : leaves) {
        if (v == 0.0) continue;
        forward += v;
        for (double t : {forward, std::nextafter(forward, 0.0), std::nextafter(forward, kInf)}) targets.push_back(t);
      }
      for (int k = 0; k < 1000; ++k) targets.push_back((static_cast<double>(k) + rng.uniform()) * tree.total() / 1000);
      std::vector<std::int64_t> slots(targets.size());
      tree.find(targets.data(), targets.size(), slots.data());
      long bad = 0;
      for (std::int64_t s : slots) bad += valid_slot(tree, s) ? 0 : 1;
      CHECK_EQ(bad, 0L);
    }
  }
}

TEST(set_with_duplicate_and_unsorted_slots_keeps_the_last) {
  SumTree tree(10);
  const std::int64_t slots[] = {7, 3, 7, 1, 3, 9, 7};
  const double values[] = {1.0, 2.0, 3.0, 4.0, 5.0, 0.0, 6.0};
  tree.set(slots, values, 7);
  CHECK_EQ(tree.leaf(7), 6.0);
  CHECK_EQ(tree.leaf(3), 5.0);
  CHECK_EQ(tree.leaf(1), 4.0);
  CHECK_EQ(tree.leaf(9), 0.0);
  CHECK_EQ(tree.total(), 15.0);
  CHECK_EQ(tree.min_positive(), 4.0);
  // Setting a slot to zero removes it from the minimum and the search.
  const std::int64_t one = 1;
  const double zero = 0.0;
  tree.set(&one, &zero, 1);
  CHECK_EQ(tree.total(), 11.0);
  CHECK_EQ(tree.min_positive(), 5.0);
  tree.set(nullptr, nullptr, 0);  // an empty batch changes nothing
  CHECK_EQ(tree.total(), 11.0);
}

// The root is a fixed function of the leaves: after any history of updates, a
// tree holds bit for bit what a tree assigned the same leaves holds.
TEST(no_drift_after_many_updates_and_assign_rebuilds) {
  Rng rng(4);
  for (std::size_t capacity : {1, 6, 64, 1001, 20000}) {
    SumTree updated(capacity);
    std::vector<double> leaves(capacity, 0.0);
    std::vector<std::int64_t> slots(64);
    std::vector<double> values(64);
    for (int step = 0; step < 3000; ++step) {
      for (std::size_t k = 0; k < slots.size(); ++k) {
        slots[k] = static_cast<std::int64_t>(rng.below(capacity));
        values[k] = rng.below(8) == 0 ? 0.0 : pe_ddpg_test::log_uniform(rng, 1e-8, 1e8);
        leaves[static_cast<std::size_t>(slots[k])] = values[k];
      }
      updated.set(slots.data(), values.data(), slots.size());
    }
    SumTree assigned(capacity);
    assigned.assign(leaves.data(), capacity);
    CHECK_EQ(updated.total(), assigned.total());
    CHECK_EQ(updated.min_positive(), assigned.min_positive());
    CHECK_REL(updated.total(), fsum(leaves), 1e-12);
    std::vector<double> targets(2000);
    for (auto& t : targets) t = rng.uniform() * updated.total();
    std::vector<std::int64_t> a(targets.size()), b(targets.size());
    updated.find(targets.data(), targets.size(), a.data());
    assigned.find(targets.data(), targets.size(), b.data());
    CHECK(a == b);

    // assign with fewer values zeroes the rest, whatever was there.
    const std::size_t n = capacity / 2;
    std::vector<double> half(n, 2.0);
    updated.assign(half.data(), n);
    for (std::size_t i = 0; i < capacity; ++i) REQUIRE(updated.leaf(i) == (i < n ? 2.0 : 0.0));
    CHECK_EQ(updated.total(), 2.0 * static_cast<double>(n));
    CHECK_EQ(updated.min_positive(), n > 0 ? 2.0 : kInf);
  }
}

TEST(bytes_for_saturates_and_huge_capacities_never_allocate) {
  CHECK(SumTree::bytes_for(1) >= sizeof(double) * 2);
  CHECK(SumTree::bytes_for(1000) < SumTree::bytes_for(100000));
  const std::size_t max = std::numeric_limits<std::size_t>::max();
  CHECK_EQ(SumTree::bytes_for((std::size_t{1} << 62) + 1), max);
  CHECK_EQ(SumTree::bytes_for(max), max);
  CHECK(SumTree::bytes_for(std::size_t{1} << 62) > (std::size_t{1} << 62));  // no wrap-around to something small
  CHECK_THROWS(SumTree(max), pe_ddpg::OutOfMemory);
  CHECK_THROWS(SumTree((std::size_t{1} << 62) + 1), pe_ddpg::OutOfMemory);
}

PE_DDPG_TEST_MAIN()
