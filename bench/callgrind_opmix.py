"""Op mix of a callgrind run made with --dump-instr=yes (bench/mcu_callgrind.sh):
self instructions per address joined with objdump's mnemonics, grouped into f32
arithmetic, f32 movement / conversion / comparison, and integer + control."""
import re, subprocess, sys, collections
out, exe = sys.argv[1], sys.argv[2]
mn = {}
for line in subprocess.run(["objdump", "-d", "--no-show-raw-insn", exe], capture_output=True, text=True).stdout.splitlines():
    m = re.match(r"\s+([0-9a-f]+):\s+(\S+)", line)
    if m:
        mn[int(m.group(1), 16)] = m.group(2)
cost = collections.Counter()
addr = 0
skip = False
obj_ok = True
names = {}
for line in open(out):
    if line.startswith("ob="):
        m = re.match(r"ob=\((\d+)\)\s*(.*)", line.strip())
        if m:
            if m.group(2):
                names[m.group(1)] = m.group(2)
            name = names.get(m.group(1), "")
        else:
            name = line[3:].strip()
        obj_ok = name.endswith(exe.split("/")[-1])
        continue
    mc = re.match(r"cob=\((\d+)\)\s+(\S.*)", line.strip())
    if mc:
        names[mc.group(1)] = mc.group(2)
        continue
    if line.startswith("calls="):
        skip = True
        continue
    parts = line.split()
    if not parts or not re.match(r"^(0x[0-9a-f]+|\+[0-9]+|-[0-9]+|\*)$", parts[0]):
        continue
    a = parts[0]
    if a.startswith("0x"): addr = int(a, 16)
    elif a[0] == "+": addr += int(a[1:])
    elif a[0] == "-": addr -= int(a[1:])
    if skip:
        skip = False
        continue
    c = int(parts[-1]) if len(parts) >= 3 else 0
    if obj_ok:
        cost[mn.get(addr, "?")] += c
    else:
        cost["(other objects: libc, loader)"] += c
farith = re.compile(r"^v?(add|sub|mul|div|sqrt|min|max|rcp|rsqrt|fmadd|fmsub|fnmadd|fnmsub|vfmadd\w*|vfnmadd\w*|vfmsub\w*|and|andn|or|xor|round|hadd)(ss|ps|sd|pd)$")
fmove = re.compile(r"^v?(mov\w*(ss|ps|sd|pd)|movhlps|movlhps|unpck\w+|shufps|shufpd|blend\w*|insertps|extractps|cvt\w+|u?comis[sd]|cmp\w*(ss|ps)|movmskps|broadcastss|vbroadcast\w+|vperm\w+|vinsertf128|vextractf128)$")
groups = collections.Counter()
for k, v in cost.items():
    if farith.match(k) or k.startswith("vfmadd") or k.startswith("vfnmadd"):
        groups["f32 arithmetic"] += v
    elif fmove.match(k):
        groups["f32 movement, conversion, comparison"] += v
    elif k.startswith("(other"):
        groups[k] += v
    else:
        groups["integer, address, load/store, control"] += v
tot = sum(groups.values())
for g, v in groups.most_common():
    print(f"{g:42s} {v:>16,d}  {100*v/tot:5.1f}%")
print(f"{'total':42s} {tot:>16,d}")
print("top mnemonics:", ", ".join(f"{k} {100*v/tot:.1f}%" for k, v in cost.most_common(15)))
packed = sum(v for k, v in cost.items() if k.endswith("ps") and (farith.match(k) or fmove.match(k)))
scalar = sum(v for k, v in cost.items() if k.endswith("ss") and (farith.match(k) or fmove.match(k)))
print(f"packed (4-lane) f32 instructions {packed:,d} ({100*packed/tot:.1f}%), scalar f32 {scalar:,d} ({100*scalar/tot:.1f}%)")
print(f"with every packed f32 instruction as 4 scalar ones: {tot + 3*packed:,d} ({(tot+3*packed)/tot:.2f}x)")
