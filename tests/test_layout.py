"""The package's shape: imports run one way, no module reads another's private names, and the
entry scripts are thin (their work lives in the package, where tests call it)."""

import ast
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, 'mjx_kandreamer')
# Each module may import only modules before it. Leaves (no package imports) come first.
ORDER = ('config', 'provenance', 'dists', 'optim', 'replay', 'checkpoint', 'logger', 'parallel',
         'video', 'runs', 'stopping', 'layers', 'kan', 'nets', 'rssm', 'rssm_manual', 'heads',
         'agent', 'loop', 'probe', 'preflight', 'trainer', 'report', 'sweep')


def _modules():
  return sorted(f[:-3] for f in os.listdir(PACKAGE) if f.endswith('.py') and f != '__init__.py')


def _imports(name):
  """{module: local alias} of the package modules `name` imports."""
  tree = ast.parse(open(os.path.join(PACKAGE, f'{name}.py')).read())
  out = {}
  for node in ast.walk(tree):
    if isinstance(node, ast.ImportFrom) and node.module == 'mjx_kandreamer':
      out.update({a.name: a.asname or a.name for a in node.names})
    elif isinstance(node, ast.ImportFrom) and (node.module or '').startswith('mjx_kandreamer.'):
      out.setdefault(node.module.split('.', 1)[1], None)
  return out


def test_every_module_is_placed_and_imports_only_earlier_ones():
  assert sorted(ORDER) == _modules()
  for name in ORDER:
    for dep in _imports(name):
      assert ORDER.index(dep) < ORDER.index(name), f'{name} imports {dep}, which comes after it'


def test_no_module_reads_another_modules_private_names():
  for name in ORDER:
    text = open(os.path.join(PACKAGE, f'{name}.py')).read()
    for dep, alias in _imports(name).items():
      if alias:
        assert not re.search(rf'\b{alias}\._[a-z]', text), f'{name} reads a private name of {dep}'
    tree = ast.parse(text)
    for node in ast.walk(tree):
      if isinstance(node, ast.ImportFrom) and (node.module or '').startswith('mjx_kandreamer'):
        private = [a.name for a in node.names if a.name.startswith('_')]
        assert not private, f'{name} imports {private} from {node.module}'


def test_entry_scripts_are_thin():
  """train.py, report.py and sweep.py parse or pass their arguments to the package's main."""
  for name in ('train.py', 'report.py', 'sweep.py'):
    tree = ast.parse(open(os.path.join(ROOT, name)).read())
    functions = [n.name for n in tree.body if isinstance(n, ast.FunctionDef)]
    assert set(functions) <= {'parse_args', 'main'}, (name, functions)
    assert tree.body[-1].end_lineno < 80, name
