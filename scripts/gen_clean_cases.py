"""Write tests/fixtures/umt5/clean_cases.json: inputs and Python's own result of FastWAM's
`whitespace_clean(basic_clean(text))` (ftfy absent, `regex` package installed, as FastWAM runs).
Run: python3 scripts/gen_clean_cases.py > tests/fixtures/umt5/clean_cases.json
"""
import html
import json
import sys

import regex as re


def basic_clean(text):
    text = html.unescape(html.unescape(text))
    return text.strip()


def whitespace_clean(text):
    text = re.sub(r'\s+', ' ', text)
    return text.strip()


inputs = [
    "put both the alphabet soup and the tomato sauce in the basket",
    "  Kindly\tpick up the black bowl &amp; then\n place it on the plate,  thanks!  ~ ",
    "&amp;amp; twice &amp;lt;b&amp;gt;",
    "legacy &amp and &copy2026 &notin &notit; &ampx",
    "numeric &#65;&#x42;&#X43 &#128; &#0; &#xD800; &#1114112; &#x110000; &#99999999999999999999;",
    "invalid cp &#x1; &#xb; &#xfffe; &#x10ffff;",
    "no ref & alone &; &#; &#x; &# x & amp;",
    "long &abcdefghijklmnopqrstuvwxyzabcdefghij; end",
    "unicode &nbsp;nbsp\u00a0and\u2003em\u3000ideo\u0085nel\u2028ls",
    "\x1c\x1dfile seps\x1e inside\x1f \x1c end\x1f",
    "\u200bzero width\u200b stays",
    "mixed &AMP; &Amp; &AElig &aacute;x &fjlig; &NotNestedGreaterGreater;",
    "",
    "   \t\n  ",
    "&lt;&lt;&lt;",
    "caf\u00e9 &eacute; na\u00efve",
]
out = [{"raw": s, "cleaned": whitespace_clean(basic_clean(s))} for s in inputs]
json.dump(
    {"python": sys.version.split()[0], "regex": re.__version__, "cases": out},
    sys.stdout,
    ensure_ascii=True,
    indent=1,
)
sys.stdout.write("\n")
