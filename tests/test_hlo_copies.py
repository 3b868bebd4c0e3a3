"""bench/hlo_copies.py: the entry computation's whole-buffer copies, and which copy zeros."""

from bench import hlo_copies

HLO = "\n".join([
    "%body (t: (s32[], bf16[4,8])) -> (s32[], bf16[4,8]) {",
    "  %inner = bf16[4,8]{1,0} copy(%x)",  # inside a loop body: not an entry copy
    "}",
    "",
    "ENTRY %main.1 (p: f32[28,64], q: bf16[4,8]) -> (f32[28,64], bf16[4,8]) {",
    "  %p = f32[28,64]{1,0} parameter(0)",
    "  %wrapped_broadcast.2 = bf16[24,16,1025]{2,1,0} fusion(%c), kind=kLoop, calls=%wb",
    "  %copy.3 = bf16[24,16,1025]{2,1,0} copy(%wrapped_broadcast.2)",
    "  %copy.4 = f32[28,64]{1,0} copy(%p)",
    "  ROOT %t = (f32[28,64], bf16[4,8]) tuple(%copy.4, %q)",
    "}",
])


def test_entry_copies_are_sized_and_those_of_a_broadcast_marked():
    rows = hlo_copies.entry_copies(HLO)
    assert [(r["name"], r["bytes"], r["of_broadcast"]) for r in rows] == [
        ("copy.3", 2 * 24 * 16 * 1025, True), ("copy.4", 4 * 28 * 64, False)]
    assert rows[0]["operand"] == "wrapped_broadcast.2" and rows[0]["type"] == "bf16[24,16,1025]"


def test_main_on_the_tiny_config_prints_its_table(capsys):
    assert hlo_copies.main(["--config", "tiny", "--remat", "dots", "--batch", "8", "--top", "3"]) == 0
    out = capsys.readouterr().out
    assert "entry-computation copies:" in out and "| copy | result | GB |" in out
