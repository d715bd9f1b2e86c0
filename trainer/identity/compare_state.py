# Two trainer states (trainer.safetensors) compared tensor by tensor: how
# many both hold, how many of those differ, and the tensor groups only one
# holds. `python3 trainer/identity/compare_state.py BEFORE AFTER`
import json, struct, sys
def load(p):
    b = open(p, 'rb').read()
    n = struct.unpack('<Q', b[:8])[0]
    h = json.loads(b[8:8+n]); data = b[8+n:]
    return {k: data[v['data_offsets'][0]:v['data_offsets'][1]] for k, v in h.items() if k != '__metadata__'}
a, b = load(sys.argv[1]), load(sys.argv[2])
common = set(a) & set(b)
diff = [k for k in common if a[k] != b[k]]
only_a = sorted(set(a) - set(b)); only_b = sorted(set(b) - set(a))
pref = lambda ks: sorted({k.split('.')[0] + ('.' + k.split('.')[1] if k.startswith('adam') else '') + ('.' + k.split('.')[2] if k.startswith('adam') else '') for k in ks})
print(f"{len(common)} tensors in both, {len(diff)} differ; only before: {len(only_a)} {pref(only_a)}; only after: {len(only_b)} {pref(only_b)}")
