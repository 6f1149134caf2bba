<!-- The sphere test of the seed paper as a Mitsuba 3 scene: a BTF sphere on a BTF floor under a
     point light, with a dim sky so that the path tracer's BSDF samples carry light too.
     Render with `mlvq mitsuba` (examples/mitsuba/render.sh); $KEY values are set with -D KEY=VALUE.
     The default material set is the one packaged with mlvq; its paths are relative to this file. -->
<scene version="3.0.0">
    <default name="filename" value="../../mlvq/data/default.mlvq"/>
    <default name="ball" value="default"/>
    <default name="floor" value="tiles"/>
    <default name="quality" value="standard"/>
    <default name="sampling" value="importance"/>
    <default name="spp" value="16"/>
    <default name="width" value="640"/>
    <default name="height" value="360"/>
    <default name="max_depth" value="4"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, -4, 1.6" target="0, 0, 0.5" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="point">
        <point name="position" x="2.5" y="-3" z="4"/>
        <rgb name="intensity" value="30"/>
    </emitter>
    <emitter type="constant">
        <rgb name="radiance" value="0.08"/>
    </emitter>

    <shape type="sphere">
        <point name="center" x="0" y="0" z="0.6"/>
        <float name="radius" value="0.6"/>
        <bsdf type="mlvq">
            <string name="filename" value="$filename"/>
            <string name="material" value="$ball"/>
            <string name="quality" value="$quality"/>
            <string name="sampling" value="$sampling"/>
            <float name="uv_scale" value="4"/>
        </bsdf>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="4"/>
        </transform>
        <bsdf type="mlvq">
            <string name="filename" value="$filename"/>
            <string name="material" value="$floor"/>
            <string name="quality" value="$quality"/>
            <string name="sampling" value="$sampling"/>
            <float name="uv_scale" value="4"/>
        </bsdf>
    </shape>
</scene>
