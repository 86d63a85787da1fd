<!-- Material preview: a sphere on a plane with a tabulated_microfacet material, lit by a
     point light. Render with:  fit-material render scenes/preview.xml -o preview.exr
     Parameters (override with -D name=value in Mitsuba, or keyword arguments of
     mi.load_file): material (a material folder, relative to this file), spp, width, height. -->
<scene version="3.0.0">
    <default name="material" value="materials/brushed_satin"/>
    <default name="spp" value="64"/>
    <default name="width" value="320"/>
    <default name="height" value="240"/>

    <integrator type="direct"/>

    <sensor type="perspective">
        <float name="fov" value="35"/>
        <transform name="to_world">
            <lookat origin="0, -5.5, 3.2" target="0, 0, -0.2" up="0, 0, 1"/>
        </transform>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <rfilter type="box"/>
        </film>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
    </sensor>

    <bsdf type="tabulated_microfacet" id="material">
        <string name="filename" value="$material"/>
    </bsdf>

    <shape type="sphere">
        <float name="radius" value="1"/>
        <ref id="material"/>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <scale value="3"/>
            <translate z="-1"/>
        </transform>
        <ref id="material"/>
    </shape>

    <emitter type="point">
        <point name="position" x="2" y="-2" z="4"/>
        <rgb name="intensity" value="60"/>
    </emitter>
    <emitter type="constant">
        <rgb name="radiance" value="0.05"/>
    </emitter>
</scene>
