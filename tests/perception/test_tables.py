"""Result tables: aligned text for the terminal and Markdown for reports, one cell format."""

import numpy as np

from perception.tables import format_table


def test_text_table_right_aligns_columns_under_a_rule():
    out = format_table(["name", "p"], [("a", 0.123456), ("long name", 12)])
    assert out == ("     name       p\n"
                   "---------  ------\n"
                   "        a  0.1235\n"
                   "long name      12")


def test_markdown_table_and_missing_values():
    rows = [("uncal", float("nan"), np.float64(0.5)), ("obj-cal", 1e-5, 3)]
    assert format_table(["method", "ECE", "n"], rows, markdown=True) == (
        "| method | ECE | n |\n"
        "|---|---|---|\n"
        "| uncal | – | 0.5 |\n"
        "| obj-cal | 1e-05 | 3 |")
    text = format_table(["method", "ECE", "n"], rows, ".2f")
    assert text.splitlines()[2] == "  uncal     –  0.50"


def test_a_table_without_rows_is_its_header():
    assert format_table(["a", "bb"], []) == "a  bb\n-  --"
