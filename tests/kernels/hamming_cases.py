"""The names of the seeded matching problems (``make_case`` in conftest builds them), for
``pytest.mark.parametrize`` in every kernel test, and the seed of each."""

CASE_SEEDS = {
    "no_queries": 1,
    "no_train_rows": 2,
    "no_segments": 3,
    "empty_segments": 4,
    "single_row_segments": 5,
    "odd_sizes": 6,
    "one_query": 7,
    "duplicates": 8,
    "many_ties": 9,
    "extremes": 10,
    "long_segments": 11,
    "large": 12,
}
CASES = list(CASE_SEEDS)
